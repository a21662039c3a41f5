#!/usr/bin/env python3
"""Stop-threshold schedules replayed from one traced run, without running the model again.

    dart-vln eval --task r2r --split val_seen --stop-threshold off --trace T.jsonl --out E.json
    python3 scripts/stop-schedules.py --task r2r --split val_seen T.jsonl E.json

A threshold rule only ends an episode earlier than plain argmax (STOP where STOP's probability
reaches tau), and up to that decision the run is the plain one, so every schedule "tau0 before
decision T, tau1 from T on" can be scored from the plain run's trace: the trajectory is cut
where the first decision that reaches the schedule stood. Each schedule's trajectories are
scored by `dart-vln score` ($DART_VLN_BIN, else target/release/dart-vln, else on PATH). Prints
the constant thresholds and the best schedules by SR + SPL (choose on val seen).
"""
import argparse
import itertools
import json
import os
import shutil
import subprocess
import sys
import tempfile

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--task", default="r2r")
ap.add_argument("--split", default="val_seen")
ap.add_argument("--top", type=int, default=10)
ap.add_argument("trace")
ap.add_argument("trajectories")
a = ap.parse_args()

binary = os.environ.get("DART_VLN_BIN") or (
    "target/release/dart-vln" if os.path.exists("target/release/dart-vln") else shutil.which("dart-vln")
)
if not binary:
    sys.exit("dart-vln not found: set DART_VLN_BIN")
trajs = json.load(open(a.trajectories))
steps = {}
for n, line in enumerate(open(a.trace), 1):
    try:
        d = json.loads(line)
        steps[d["instr_id"]] = d["steps"]
    except (json.JSONDecodeError, KeyError) as e:
        sys.exit(f"{a.trace}:{n}: not a trace line ({e})")
missing = [t["instr_id"] for t in trajs if t["instr_id"] not in steps]
if missing:
    sys.exit(f"{a.trace}: no decisions of {len(missing)} episodes of {a.trajectories}, e.g. {missing[0]}")


def arrivals(traj, st):
    """Index in the trajectory where each decision stood (moves between decisions are shortest
    walks, so a decision's viewpoint first appears after the previous one where it arrives)."""
    vps = [p[0] for p in traj["trajectory"]]
    idx = [0]
    for s in st[1:]:
        j = idx[-1] + 1
        while j < len(vps) and vps[j] != s["viewpoint"]:
            j += 1
        if j == len(vps):
            sys.exit(f"{traj['instr_id']}: decision at {s['viewpoint']} is not on the trajectory")
        idx.append(j)
    return idx


arr = {t["instr_id"]: arrivals(t, steps[t["instr_id"]]) for t in trajs}
# A STOP that is not the argmax was a decoding rule's: the replay needs a plain argmax run.
for i, st in steps.items():
    for s in st:
        q = [p - d for p, d in zip(s["probs"], s["penalties"])]
        if s["action"] == 0 and q[0] < max(q):
            sys.exit(f"{i}: STOP was not the argmax; trace a run with --stop-threshold off")


def quartiles(xs):
    xs = sorted(xs)
    return " / ".join(f"{xs[min(len(xs) - 1, int(q * len(xs)))]:.3f}" for q in (0.25, 0.5, 0.75)) if xs else "-"


stopped = [st[-1]["probs"][0] for st in steps.values() if st and st[-1]["action"] == 0]
walked_on = [max(s["probs"][0] for s in st) for st in steps.values() if st and st[-1]["action"] != 0]
print(f"{len(stopped)} episodes chose STOP, at a STOP probability of {quartiles(stopped)} (quartiles);")
print(f"{len(walked_on)} never did; their best STOP probability on the way: {quartiles(walked_on)}\n")


def replay(tau0, turn, tau1):
    out = []
    for t in trajs:
        cut = None
        for k, s in enumerate(steps[t["instr_id"]]):
            if s["action"] == 0:
                break
            if s["probs"][0] >= (tau0 if k < turn else tau1):
                cut = arr[t["instr_id"]][k]
                break
        out.append(t if cut is None else {**t, "trajectory": t["trajectory"][: cut + 1]})
    return out


def score(ts):
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(ts, f)
    try:
        r = subprocess.run(
            [binary, "-q", "score", "--task", a.task, "--split", a.split, "--json", f.name],
            capture_output=True, text=True,
        )
    finally:
        os.unlink(f.name)
    if r.returncode != 0:
        sys.exit(r.stderr.strip())
    return json.loads(r.stdout)


def row(name, s):
    return f"| {name} | {s['SR']:.2f} | {s['SPL']:.2f} | {s['TL']:.2f} | {s['SR'] + s['SPL']:.2f} |"


print("| schedule | SR | SPL | TL | SR + SPL |\n|---|---|---|---|---|")
print(row("off (the traced run)", score(trajs)))
for tau in [0.2, 0.25, 0.3, 0.35, 0.4, 0.5]:
    print(row(f"{tau} throughout", score(replay(tau, 0, tau))))
grid = []
for tau0, turn, tau1 in itertools.product([0.3, 0.35, 0.4, 0.5], [3, 5, 7, 9, 11], [0.1, 0.15, 0.2, 0.25, 0.3]):
    if tau1 < tau0:
        s = score(replay(tau0, turn, tau1))
        grid.append((s["SR"] + s["SPL"], f"{tau0} before decision {turn}, {tau1} from it", s))
grid.sort(key=lambda g: -g[0])
print(f"\nbest {a.top} of {len(grid)} two-stage schedules:")
for _, name, s in grid[: a.top]:
    print(row(name, s))
