#!/usr/bin/env bash
# Rig ID of a model's discovery over a grid of clusterings: focal tolerance
# 0.2, 0.5 and off (1000), each at merge thresholds 1, 1.5, 2 and 3 (the
# columns "model's", x1.5, x2, x3 of rig_id_bound), on logs with ground truth.
# How models/metadata-free/discovery.json was chosen.
#
#   scripts/discovery-sweep.sh MODEL_DIR LOG...
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 MODEL_DIR LOG..." >&2
  exit 2
fi
model=$(readlink -f "$1"); shift
root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --quiet --manifest-path "$root/Cargo.toml" --example rig_id_bound
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
ln -s "$model/config.json" "$model/model.safetensors" "$scratch/"
for focal in 0.2 0.5 1000; do
  echo "{\"focal_tolerance\": $focal}" > "$scratch/discovery.json"
  echo "focal tolerance $focal:"
  "$root/target/release/examples/rig_id_bound" "$scratch" --scales 1.5,2,3 "$@"
done
