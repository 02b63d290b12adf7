#!/usr/bin/env python3
"""Median training losses of a run's loss.csv, split by which metadata each
step's sample kept (columns kept_camera, kept_time, kept_rig), per bin of steps.

  scripts/loss-by-metadata.py runs/unstr/loss.csv [STEPS_PER_BIN]

Settings: all (camera id, time and rig raymap kept), none (all three
dropped), rig kept, rig dropped (with camera id or time kept). The last column
is the median pose loss of the steps whose rig loss is above 0.5: without rig
metadata, a proxy for samples with more than one camera. Old loss.csv files
(before those columns) have nothing to split. The kept_* columns count samples,
so the split is per sample only for runs of one sample per step (the
default); steps that count more than one sample are left out.
"""
import csv
import statistics
import sys


def setting(row):
    kept = (row["kept_camera"], row["kept_time"], row["kept_rig"])
    if kept == ("1", "1", "1"):
        return "all"
    if kept == ("0", "0", "0"):
        return "none"
    return "rig kept" if kept[2] == "1" else "rig dropped"


def main():
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    path = sys.argv[1]
    per_bin = int(sys.argv[2]) if len(sys.argv) == 3 else 250
    with open(path, newline="") as f:
        rows = [
            r
            for r in csv.DictReader(f)
            if r.get("kept_rig")
            and all(r[k] in ("0", "1") for k in ("kept_camera", "kept_time", "kept_rig"))
        ]
    if not rows:
        sys.exit(f"{path}: no one-sample steps with kept_camera/kept_time/kept_rig columns")
    bins = {}
    for row in rows:
        key = ((int(row["step"]) - 1) // per_bin, setting(row))
        bins.setdefault(key, []).append((float(row["pose"]), float(row["rig"])))
    print(f"{'steps':<13} {'setting':<12} {'n':>5} {'pose':>7} {'rig':>7} {'pose, rig>0.5':>14}")
    for (b, name), losses in sorted(bins.items()):
        hard = [pose for pose, rig in losses if rig > 0.5]
        hard_median = f"{statistics.median(hard):.3f} ({len(hard)})" if hard else "-"
        print(
            f"{b * per_bin + 1:>6}-{(b + 1) * per_bin:<6} {name:<12} {len(losses):>5}"
            f" {statistics.median(p for p, _ in losses):7.3f}"
            f" {statistics.median(r for _, r in losses):7.3f} {hard_median:>14}"
        )


if __name__ == "__main__":
    main()
