"""mAA@30 of eval's frame pairs split by kind, from pair-error-dump.patch's
stderr lines (DUMP label i j timestep_i timestep_j rotation_deg translation_deg):
python3 docs/experiments/pair-errors.py err.txt all ref-ahead"""
import collections
import sys

windows = collections.defaultdict(list)
for line in open(sys.argv[1]):
    if not line.startswith("DUMP "):
        continue
    _, label, i, j, ti, tj, rotation, translation = line.split()
    if (i, j) == ("0", "1"):
        windows[label].append([])
    windows[label][-1].append((float(rotation), float(translation), ti == tj))


def maa(ws, error):
    """Mean over windows of the accuracy averaged over thresholds 1..30 deg."""
    ws = [w for w in ws if w]
    per_window = [sum(sum(error(p) < t for p in w) / len(w) for t in range(1, 31)) / 30 for w in ws]
    return 100 * sum(per_window) / len(per_window)


for label in sys.argv[2:]:
    ws = windows[label]
    same = [[p for p in w if p[2]] for w in ws]
    cross = [[p for p in w if not p[2]] for w in ws]
    print(
        f"{label}: windows {len(ws)}, mAA@30 {maa(ws, lambda p: max(p[0], p[1])):.1f}, "
        f"rotation only {maa(ws, lambda p: p[0]):.1f}, translation only {maa(ws, lambda p: p[1]):.1f}, "
        f"translation only: one timestep {maa(same, lambda p: p[1]):.1f}, across {maa(cross, lambda p: p[1]):.1f}"
    )
