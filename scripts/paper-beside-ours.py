#!/usr/bin/env python3
"""Prints the paper's Tables I-III beside ours, as markdown, Δ against each side's own baseline.

    python3 scripts/paper-beside-ours.py R2R_RESULTS REVERIE_RESULTS [PAPER_TABLES_JSON]

R2R_RESULTS / REVERIE_RESULTS are `dart-vln compare` results folders (their summary.json) of
val unseen; PAPER_TABLES_JSON defaults to ../shared/design/paper-tables.json (a transcription of
the paper's tables). docs/results.md's section "The paper's figures beside ours" is this output.
"""
import json
import sys
from pathlib import Path

VARIANTS = ["baseline", "update-only", "decay-only", "full-mode", "decay+anti-loop"]


def ours(folder):
    s = json.loads((Path(folder) / "summary.json").read_text())
    return s, {v["variant"]: v for v in s["variants"]}


def delta(x, b, whole=False):
    if x is None or b is None:
        return "–"
    return f"{x - b:+d}" if whole else f"{x - b:+.2f}"


def pct(x, b):
    return f"{100 * (x / b - 1):+.0f} %"


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    paper_path = sys.argv[3] if len(sys.argv) > 3 else "../shared/design/paper-tables.json"
    paper = json.loads(Path(paper_path).read_text())
    r2r_s, r2r = ours(sys.argv[1])
    rev_s, rev = ours(sys.argv[2])
    for s, name in [(r2r_s, "r2r"), (rev_s, "reverie")]:
        if s["task"] != name or s["split"] != "val_unseen":
            sys.exit(f"{name}: expected a val_unseen results folder, got {s['task']} {s['split']}")
    out = []
    p1 = paper["table1_r2r"]["val_unseen"]
    out.append("### Table I — R2R val unseen (variants: Δ vs baseline)\n")
    out.append("| variant | paper TL | ours TL | paper NE | ours NE | paper SR | ours SR | paper SPL | ours SPL | paper runtime (GPU) | ours runtime (2 cores) |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|")
    pb, ob = p1["baseline"], r2r["baseline"]
    for v in VARIANTS:
        p, o = p1[v], r2r[v]
        if v == "baseline":
            out.append(f"| {v} | {p['TL']:.2f} | {o['summary']['TL']:.2f} | {p['NE']:.2f} | {o['summary']['NE']:.2f} | {p['SR']} | {o['summary']['SR']:.2f} | {p['SPL']} | {o['summary']['SPL']:.2f} | {p['runtime_s']:.0f} s | {o['runtime_s']:.1f} s |")
            continue
        cells = [v]
        for k in ["TL", "NE", "SR", "SPL"]:
            cells += [delta(p[k], pb[k], whole=isinstance(p[k], int)), delta(o["summary"][k], ob["summary"][k])]
        cells += [pct(p["runtime_s"], pb["runtime_s"]), pct(o["runtime_s"], ob["runtime_s"])]
        out.append("| " + " | ".join(cells) + " |")

    p2 = paper["table2_reverie"]["val_unseen"]
    keys = ["TL", "OSR", "SR", "SPL", "RGS", "RGSPL"]
    out.append("\n### Table II — REVERIE val unseen (variants: Δ vs baseline)\n")
    out.append("| variant | " + " | ".join(f"paper {k} | ours {k}" for k in keys) + " | paper runtime | ours runtime |")
    out.append("|---|" + "---|" * (2 * len(keys) + 2))
    pb, ob = p2["baseline"], rev["baseline"]
    for v in VARIANTS:
        p, o = p2[v], rev[v]
        cells = [v]
        for k in keys:
            if v == "baseline":
                cells += [f"{p[k]:.2f}", f"{o['summary'][k]:.2f}"]
            else:
                cells += [delta(p[k], pb[k]), delta(o["summary"][k], ob["summary"][k])]
        if v == "baseline":
            cells += [f"{p['runtime_s']:.0f} s", f"{o['runtime_s']:.1f} s"]
        else:
            cells += [pct(p["runtime_s"], pb["runtime_s"]), pct(o["runtime_s"], ob["runtime_s"])]
        out.append("| " + " | ".join(cells) + " |")

    out.append("\n### Table III — behaviour, val unseen\n")
    out.append("| task | variant | paper backtrack rate (%) | ours | paper avg steps | ours | paper avg TL | ours |")
    out.append("|---|---|---|---|---|---|---|---|")
    for task, mine in [("r2r", r2r), ("reverie", rev)]:
        for v, p in paper["table3_behaviour"][task]["val_unseen"].items():
            o = mine[v]["summary"]
            out.append(f"| {task.upper() if task == 'r2r' else 'REVERIE'} | {v} | {p['backtrack_rate_pct']:.2f} | {o['backtrack_rate']:.2f} | {p['avg_steps']:.2f} | {o['steps']:.2f} | {p['avg_TL']:.2f} | {o['TL']:.2f} |")
    print("\n".join(out))


if __name__ == "__main__":
    main()
