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

import json
import os
import struct
import sys

PREFIX = "param."


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    checkpoint, out = sys.argv[1], sys.argv[2]
    try:
        with open(os.path.join(checkpoint, "state.json")) as f:
            state = json.load(f)
        model_config, step = state["model_config"], state["step"]
        with open(os.path.join(checkpoint, "state.safetensors"), "rb") as f:
            blob = f.read()
        (header_len,) = struct.unpack("<Q", blob[:8])
        header = json.loads(blob[8 : 8 + header_len])
    except (OSError, KeyError, ValueError, struct.error) as e:
        print(f"{checkpoint}: not a rig3r checkpoint: {e}", file=sys.stderr)
        return 1
    data = blob[8 + header_len :]
    names = sorted(k for k in header if k.startswith(PREFIX))
    if not names:
        print(f"{checkpoint}: no {PREFIX}* tensors", file=sys.stderr)
        return 1
    new_header, chunks, offset = {}, [], 0
    for name in names:
        entry = header[name]
        start, end = entry["data_offsets"]
        if not (0 <= start <= end <= len(data)):
            print(f"{checkpoint}: {name} lies outside the file", file=sys.stderr)
            return 1
        chunks.append(data[start:end])
        new_header[name[len(PREFIX) :]] = {
            "dtype": entry["dtype"],
            "shape": entry["shape"],
            "data_offsets": [offset, offset + end - start],
        }
        offset += end - start
    encoded = json.dumps(new_header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)  # the data stays 8-byte aligned
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(model_config, f, indent=2)
    weights = os.path.join(out, "model.safetensors")
    with open(weights + ".partial", "wb") as f:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        for chunk in chunks:
            f.write(chunk)
    os.replace(weights + ".partial", weights)
    print(f"{out}: {len(names)} tensors of step {step}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
