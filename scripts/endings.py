#!/usr/bin/env python3
"""How a variant's episodes ended, and what each group scored.

    python3 scripts/endings.py RESULTS_DIR [VARIANT]

RESULTS_DIR is a `dart-vln compare` folder: its `<VARIANT>.jsonl` journal (default baseline)
gives each episode's `stop_reason`, its per_episode.csv the scores. Prints, per ending (stop,
critic = stopped by the STOP critic's rule, max_steps = never chose STOP and ran to
the decision limit, no_node_left, patience), the episode count
and their mean SR, OSR, SPL, RGS, TL, backtracks and share of path hops onto visited nodes.

Then where the SPL of the successful episodes goes: per ending and path shape (no viewpoint
visited twice; the end is a viewpoint visited before, i.e. the walk came back to stop there;
other revisits), the successes and the SPL points they lose against a perfect path (sum of
1 − SPL over the split's episode count, so the column adds up to the success-weighted share
of 100 − SPL). For walks that came back to stop, the last column is an oracle: the SPL points
they would gain had they ended at their first arrival on that node (path length to there from
the scan's connectivity file, under $DART_VLN_DATA, else ../shared/data).
"""
import csv
import json
import math
import os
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

print()
data = Path(os.environ.get("DART_VLN_DATA", Path(__file__).resolve().parent.parent.parent / "shared" / "data"))
positions = {}


def first_arrival_spl(scan, path, reference):
    """SPL had the walk ended the first time it reached its last node."""
    if scan not in positions:
        f = data / "connectivity" / f"{scan}_connectivity.json"
        try:
            positions[scan] = {n["image_id"]: n["pose"][3:12:4] for n in json.loads(f.read_text())}
        except (OSError, ValueError, KeyError, TypeError) as e:
            sys.exit(f"{f}: {e} (set DART_VLN_DATA to the benchmark data folder)")
    pos = positions[scan]
    k = path.index(path[-1])
    walked = sum(math.dist(pos[a], pos[b]) for a, b in zip(path[:k], path[1:k + 1]))
    return reference / max(reference, walked) if walked > 0 else 1.0


print("successes (SPL points of the split)")
print("ending       path shape               n  SPL lost  oracle gain")
lost = {}
gain = {}
for i, d in journal.items():
    if float(rows[i]["SR"] or 0) < 1:
        continue
    p = d["path"]
    shape = "no revisit" if len(set(p)) == len(p) else (
        "came back to stop" if p.index(p[-1]) < len(p) - 1 else "other revisits")
    key = (d["stop_reason"], shape)
    n, l = lost.get(key, (0, 0.0))
    lost[key] = (n + 1, l + 1 - float(rows[i]["SPL"]))
    if shape == "came back to stop":
        spl = first_arrival_spl(rows[i]["scan"], p, float(rows[i]["reference_length"]))
        gain[key] = gain.get(key, 0.0) + spl - float(rows[i]["SPL"])
for key, (n, l) in sorted(lost.items(), key=lambda kv: -kv[1][1]):
    oracle = f"{100 * gain[key] / len(journal):>13.2f}" if key in gain else ""
    print(f"{key[0]:<12} {key[1]:<20} {n:>5} {100 * l / len(journal):>9.2f}{oracle}")
