#!/usr/bin/env python3
"""Median pose loss of a metadata-free pair run's loss.csv, per bin of steps,
split into two-camera samples (rig loss above 0.2: the rig raymap of a
second camera is turned away from the reference's) and one-camera samples.
For runs of one two-frame sample per step with every metadata field dropped
(docs/experiments/pairs/).

  scripts/pair-loss.py runs/pairs2/loss.csv [STEPS_PER_BIN]
"""
import csv
import statistics
import sys


def main():
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    with open(sys.argv[1], newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        sys.exit(f"{sys.argv[1]}: no steps")
    per_bin = int(sys.argv[2]) if len(sys.argv) == 3 else 500
    first, last = int(rows[0]["step"]), int(rows[-1]["step"])
    print("steps          two-camera n  pose   one-camera pose")
    for low in range(first, last + 1, per_bin):
        in_bin = [r for r in rows if low <= int(r["step"]) < low + per_bin]
        two = [float(r["pose"]) for r in in_bin if float(r["rig"]) > 0.2]
        one = [float(r["pose"]) for r in in_bin if float(r["rig"]) <= 0.2]
        if two and one:
            print(
                f"{low:>6}-{low + per_bin - 1:<6}  {len(two):>12}  {statistics.median(two):.3f}"
                f"  {statistics.median(one):.3f}"
            )


if __name__ == "__main__":
    main()
