"""Read and write rig3r weights with the standard library alone.

A model directory holds `config.json` and `model.safetensors` (the names
`Rig3r::load_dir` reads). A training checkpoint holds `state.json` (with the
model config and the step) and `state.safetensors`, where the weights are
`param.NAME` beside the optimizer moments.
"""

import json
import os
import struct

PARAM_PREFIX = "param."


class WeightsError(Exception):
    pass


def _read_safetensors(path):
    """Returns {name: (dtype, shape, raw bytes)}, metadata left out."""
    try:
        with open(path, "rb") as f:
            blob = f.read()
        (header_len,) = struct.unpack("<Q", blob[:8])
        header = json.loads(blob[8 : 8 + header_len])
    except (OSError, ValueError, struct.error) as e:
        raise WeightsError(f"{path}: not a safetensors file: {e}") from e
    data = blob[8 + header_len :]
    tensors = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            start, end = entry["data_offsets"]
            dtype, shape = entry["dtype"], entry["shape"]
        except (KeyError, TypeError, ValueError) as e:
            raise WeightsError(f"{path}: bad header entry {name}: {e}") from e
        if not (0 <= start <= end <= len(data)):
            raise WeightsError(f"{path}: {name} lies outside the file")
        tensors[name] = (dtype, shape, data[start:end])
    return tensors


def read(path):
    """(model config, step or None, {name: (dtype, shape, bytes)}) of a
    checkpoint or a model directory."""
    state_json = os.path.join(path, "state.json")
    if os.path.exists(state_json):
        try:
            with open(state_json) as f:
                state = json.load(f)
            config, step = state["model_config"], state["step"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise WeightsError(f"{path}: not a rig3r checkpoint: {e}") from e
        everything = _read_safetensors(os.path.join(path, "state.safetensors"))
        tensors = {
            name[len(PARAM_PREFIX) :]: t
            for name, t in everything.items()
            if name.startswith(PARAM_PREFIX)
        }
        if not tensors:
            raise WeightsError(f"{path}: no {PARAM_PREFIX}* tensors")
        return config, step, tensors
    try:
        with open(os.path.join(path, "config.json")) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        raise WeightsError(f"{path}: neither a checkpoint nor a model directory: {e}") from e
    tensors = _read_safetensors(os.path.join(path, "model.safetensors"))
    if not tensors:
        raise WeightsError(f"{path}: model.safetensors holds no tensors")
    return config, None, tensors


def write_model(out, config, tensors):
    """Writes `out/config.json` and `out/model.safetensors` (renamed into
    place, so a reader never sees half a file)."""
    header, chunks, offset = {}, [], 0
    for name in sorted(tensors):
        dtype, shape, raw = tensors[name]
        header[name] = {
            "dtype": dtype,
            "shape": shape,
            "data_offsets": [offset, offset + len(raw)],
        }
        chunks.append(raw)
        offset += len(raw)
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)  # the data stays 8-byte aligned
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    weights = os.path.join(out, "model.safetensors")
    with open(weights + ".partial", "wb") as f:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        for chunk in chunks:
            f.write(chunk)
    os.replace(weights + ".partial", weights)
