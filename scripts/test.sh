#!/usr/bin/env bash
# The project's test command (README, .ci/run): installs the independent
# Python checkers (the MCAP project's readers, Rerun's MCAP loader) into
# .venv, then runs every Rust test.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/pip install --quiet --disable-pip-version-check -r tests/requirements.txt
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
export RIG3R_PYTHON="$PWD/.venv/bin/python"
cargo test --locked "$@"
