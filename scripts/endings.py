#!/usr/bin/env python3
"""How a variant's episodes ended, and what each group scored.

    python3 scripts/endings.py RESULTS_DIR [VARIANT]

RESULTS_DIR is a `dart-vln compare` folder: its `<VARIANT>.jsonl` journal (default baseline)
gives each episode's `stop_reason`, its per_episode.csv the scores. Prints, per ending (stop,
critic = stopped by the STOP critic's rule, max_steps = never chose STOP and ran to
the decision limit, no_node_left, patience), the episode count
and their mean SR, OSR, SPL, RGS, TL, backtracks and share of path hops onto visited nodes.
"""
import csv
import json
import sys
from pathlib import Path

folder = Path(sys.argv[1])
variant = sys.argv[2] if len(sys.argv) > 2 else "baseline"
journal = {}
for line in (folder / f"{variant}.jsonl").read_text().splitlines():
    d = json.loads(line)
    if "instr_id" in d:
        journal[d["instr_id"]] = d
rows = {r["instr_id"]: r for r in csv.DictReader(open(folder / "per_episode.csv")) if r["variant"] == variant}
missing = set(journal) ^ set(rows)
if missing:
    sys.exit(f"{folder}: journal and per_episode.csv disagree on {len(missing)} episodes, e.g. {sorted(missing)[0]}")


def mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else float("nan")


print(f"{folder} {variant}: {len(journal)} episodes")
print("ending        n      %     SR    OSR    SPL    RGS     TL  backtracks  revisited hops (%)")
known = ["stop", "critic", "max_steps", "no_node_left", "patience"]
for ending in known + sorted({d["stop_reason"] for d in journal.values()} - set(known)):
    ids = [i for i, d in journal.items() if d["stop_reason"] == ending]
    if not ids:
        continue
    f = lambda k: mean(float(rows[i][k] or 0) for i in ids)
    revisit = mean(100 * (1 - len(set(journal[i]["path"])) / len(journal[i]["path"])) for i in ids)
    print(f"{ending:<12} {len(ids):>5} {100 * len(ids) / len(journal):>6.2f} {100 * f('SR'):>6.2f} "
          f"{100 * f('OSR'):>6.2f} {100 * f('SPL'):>6.2f} {100 * f('RGS'):>6.2f} {f('TL'):>6.2f} "
          f"{f('backtracks'):>11.2f} {revisit:>19.1f}")
