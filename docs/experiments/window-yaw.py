#!/usr/bin/env python3
"""Each window's turn, written against true, from the `YAW` lines of
`turn-views-and-steps-along-heading.patch` (`XP_YAW=1 rig3r eval LOG 2> dump.txt`):
per eval row, the mean error of the heading change of the window's first
camera from its first to its last timestep (degrees per window and per
second), its median, the slope of the written rate on the true one, and the
sum of the errors over the windows.

    python3 docs/experiments/window-yaw.py dump.txt
"""
import statistics
import sys

by_row = {}
for line in open(sys.argv[1]):
    fields = line.split()
    if not fields or fields[0] != "YAW":
        continue
    # YAW row window dt SECONDS written DEG true DEG
    by_row.setdefault(fields[1], []).append(
        (float(fields[4]), float(fields[6]), float(fields[8]))
    )
for row, windows in by_row.items():
    timed = [(dt, w, t) for dt, w, t in windows if dt > 0]
    errors = [w - t for _, w, t in timed]
    rate_errors = [(w - t) / dt for dt, w, t in timed]
    true_rates = [t / dt for dt, _, t in timed]
    written_rates = [w / dt for dt, w, _ in timed]
    mean_true = statistics.mean(true_rates)
    mean_written = statistics.mean(written_rates)
    covariance = sum((a - mean_true) * (b - mean_written) for a, b in zip(true_rates, written_rates))
    variance = sum((a - mean_true) ** 2 for a in true_rates)
    print(
        f"{row:<12} windows {len(timed)}  mean error {statistics.mean(errors):.3f} deg/window, "
        f"{statistics.mean(rate_errors):.2f} deg/s (median {statistics.median(rate_errors):.2f})  "
        f"slope {covariance / variance if variance else 0.0:.2f}  sum {sum(errors):.1f} deg"
    )
