#!/usr/bin/env python3
"""Write the uniform average of the weights of several models.

    scripts/average-models.py OUT MODEL_OR_CHECKPOINT...
    scripts/average-models.py runs/swa/average models/metadata-free runs/swa/checkpoint-000*

Each input is a model directory (config.json, model.safetensors) or a
training checkpoint (state.json, state.safetensors). They must share one
model config and the same tensors. OUT gets config.json and
model.safetensors, each tensor the mean of the inputs' (accumulated in
double precision, stored as F32): stochastic weight averaging over the
snapshots of one run. Only the standard library is used.
"""

import os
import struct
import sys
from array import array

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import weights  # noqa: E402


def average(paths):
    config, _, first = weights.read(paths[0])
    sums = {}
    for name, (dtype, shape, raw) in first.items():
        if dtype != "F32":
            raise weights.WeightsError(f"{paths[0]}: {name} is {dtype}; only F32 is averaged")
        sums[name] = [float(v) for v in array("f", raw)]
    for path in paths[1:]:
        other_config, _, tensors = weights.read(path)
        if other_config != config:
            raise weights.WeightsError(f"{path}: its model config differs from {paths[0]}'s")
        if set(tensors) != set(sums):
            missing = sorted(set(sums) ^ set(tensors))[:3]
            raise weights.WeightsError(f"{path}: other tensors than {paths[0]} (e.g. {missing})")
        for name, (dtype, shape, raw) in tensors.items():
            if dtype != "F32" or shape != first[name][1]:
                raise weights.WeightsError(
                    f"{path}: {name} is {dtype} {shape}, not F32 {first[name][1]}"
                )
            acc = sums[name]
            for i, v in enumerate(array("f", raw)):
                acc[i] += v
    n = len(paths)
    mean = {}
    for name, acc in sums.items():
        mean[name] = ("F32", first[name][1], array("f", (v / n for v in acc)).tobytes())
    return config, mean


def main() -> int:
    if len(sys.argv) < 3:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    out, paths = sys.argv[1], sys.argv[2:]
    if sys.byteorder != "little":
        # array("f") reads and writes the host's order; safetensors is little-endian
        print("average-models.py runs on little-endian hosts only", file=sys.stderr)
        return 1
    try:
        config, mean = average(paths)
        weights.write_model(out, config, mean)
    except (weights.WeightsError, OSError, struct.error) as e:
        print(e, file=sys.stderr)
        return 1
    print(f"{out}: {len(mean)} tensors, the mean of {len(paths)} models")
    return 0


if __name__ == "__main__":
    sys.exit(main())
