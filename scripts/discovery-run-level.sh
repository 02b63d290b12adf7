#!/usr/bin/env bash
# Run-level rig discovery of a model over min_window_share 0, 0.25, 0.5 and
# 0.75 (the rest of the clustering from the model's discovery.json, else the
# defaults): per log, the cameras found and the percent of frames that agree
# with their channels ("cameras/percent"). How min_window_share was chosen.
# Needs python3 (for reading the reports).
#
#   scripts/discovery-run-level.sh MODEL_DIR LOG...
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 MODEL_DIR LOG..." >&2
  exit 2
fi
model=$1; shift
root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --quiet --manifest-path "$root/Cargo.toml"
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
base="$model/discovery.json"
[ -f "$base" ] || base=/dev/null
echo "logs: $*"
for share in 0 0.25 0.5 0.75; do
  python3 - "$base" "$share" > "$scratch/discovery.json" <<'PY'
import json, sys
text = open(sys.argv[1]).read().strip()
config = json.loads(text) if text else {}
config["min_window_share"] = float(sys.argv[2])
print(json.dumps(config))
PY
  line="min_window_share $share:"
  for log in "$@"; do
    "$root/target/release/rig3r" process "$log" -o "$scratch/out.mcap" --model "$model" \
      --metadata none --discovery "$scratch/discovery.json" --report "$scratch/report.json" >/dev/null 2>&1
    line="$line $(python3 -c "
import json, sys
rig = json.load(open(sys.argv[1]))['discovered_rig']
print(f\"{len(rig['cameras'])}/{rig['channel_agreement_percent']:.1f}\")" "$scratch/report.json")"
  done
  echo "$line"
done
