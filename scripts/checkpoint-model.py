#!/usr/bin/env python3
"""Write the model directory of a training checkpoint.

    scripts/checkpoint-model.py runs/x/checkpoint-00056000 runs/x/model-56000

A checkpoint (`rig3r train`) holds `state.safetensors` with the weights as
`param.NAME` next to the optimizer moments, and `state.json` with the model
config. The model directory gets `config.json` and `model.safetensors` with
the weights alone, named as `Rig3r::load_dir` reads them: the same files the
run's `model/` gets at that step. Only the standard library is used, so it
runs without the test venv.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import weights  # noqa: E402


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    checkpoint, out = sys.argv[1], sys.argv[2]
    try:
        config, step, tensors = weights.read(checkpoint)
        if step is None:
            raise weights.WeightsError(f"{checkpoint}: a model directory, not a checkpoint")
        weights.write_model(out, config, tensors)
    except (weights.WeightsError, OSError) as e:
        print(e, file=sys.stderr)
        return 1
    print(f"{out}: {len(tensors)} tensors of step {step}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
