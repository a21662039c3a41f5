#!/usr/bin/env python3
"""Checks that two `dart-vln compare` results folders hold the same run: summary.json equal but
for wall times (and the shard/resume bookkeeping), and per_episode.csv and every variant's
trajectory file byte-identical. Exit 1 with the first difference otherwise.

    same_results.py MERGED_DIR SINGLE_DIR
"""
import json
import sys
from pathlib import Path

TIMES = ("runtime_s", "episode_seconds_sum", "ms_per_step", "resumed_episodes")


def summary(d: Path) -> dict:
    s = json.loads((d / "summary.json").read_text())
    s.pop("text_encoding_s", None)
    for v in s["variants"]:
        for k in TIMES:
            v.pop(k, None)
    return s


def main(a: Path, b: Path) -> int:
    sa, sb = summary(a), summary(b)
    if sa != sb:
        for k in sa:
            if sa.get(k) != sb.get(k):
                print(f"DIFFERENT: summary.json key {k!r}: {sa.get(k)!r} vs {sb.get(k)!r}"[:400])
                return 1
        print("DIFFERENT: summary.json")
        return 1
    files = ["per_episode.csv"] + [f"{v['variant']}.json" for v in sa["variants"]]
    for f in files:
        if (a / f).read_bytes() != (b / f).read_bytes():
            print(f"DIFFERENT: {f}")
            return 1
    variants = ", ".join(
        f"{v['variant']} SR {v['summary']['SR']:.2f} SPL {v['summary']['SPL']:.2f}" for v in sa["variants"]
    )
    print(f"SAME: {sa['episodes']} episodes; summary.json (but wall times), per_episode.csv and "
          f"{len(files) - 1} trajectory files identical ({variants})")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
