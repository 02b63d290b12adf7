#!/usr/bin/env python3
"""Heading and speed of one camera's written trajectory against the truth,
from the `TRAJ` lines of `trajectory-dump.patch` (`RIG3R_TRAJ_DUMP=1 rig3r
eval LOG 2> dump.txt`).

    python3 docs/experiments/trajectory.py dump.txt all [CAMERA] [EVERY]

Prints every EVERY-th frame (default 8) of camera CAMERA (default 0) of the
row labelled as `eval`'s metadata column (`all` is Calib): the heading of the
camera's optical axis in the world's horizontal plane, written and true, from
the first frame's, their difference, and the speed between frames.
"""
import math
import sys


def optical_axis(roll, pitch, yaw):
    """z column of Rz(yaw) Ry(pitch) Rx(roll) (nalgebra's euler_angles)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr)


def unwrap(angles):
    out = [angles[0]]
    for angle in angles[1:]:
        step = (angle - out[-1] + math.pi) % (2 * math.pi) - math.pi
        out.append(out[-1] + step)
    return out


def main():
    path, label = sys.argv[1], sys.argv[2]
    camera = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    every = int(sys.argv[4]) if len(sys.argv) > 4 else 8
    rows = [line.split() for line in open(path) if line.startswith("TRAJ ")]
    rows = [r for r in rows if r[1] == label and int(r[3]) == camera]
    if not rows:
        sys.exit(f"no TRAJ lines for row {label} camera {camera}")
    rows.sort(key=lambda r: int(r[4]))
    start_ns = int(rows[0][4])
    frames = []
    for r in rows:
        written, truth = [float(x) for x in r[5:8]], [float(x) for x in r[11:14]]
        heading = lambda angles: math.atan2(*reversed(optical_axis(*angles)[:2]))
        frames.append(
            (
                (int(r[4]) - start_ns) * 1e-9,
                int(r[2]),
                written,
                truth,
                heading([float(x) for x in r[8:11]]),
                heading([float(x) for x in r[14:17]]),
            )
        )
    written_heading = unwrap([f[4] for f in frames])
    true_heading = unwrap([f[5] for f in frames])
    for k in range(0, len(frames), every):
        t, window, written, truth = frames[k][:4]
        j = min(k + 1, len(frames) - 1)
        dt = max(frames[j][0] - t, 1e-9)
        w = math.degrees(written_heading[k] - written_heading[0])
        g = math.degrees(true_heading[k] - true_heading[0])
        print(
            f"t {t:5.1f} window {window:3d}  heading written {w:7.1f} true {g:7.1f} "
            f"diff {w - g:6.1f} | speed written {math.dist(frames[j][2], written) / dt:5.1f} "
            f"true {math.dist(frames[j][3], truth) / dt:5.1f}"
        )


if __name__ == "__main__":
    main()
