#!/usr/bin/env bash
# The main job (README): set up this machine, then run the full FQI pipeline with defaults.
# Extra arguments go to the `fqi` binary, e.g. `bash scripts/run.sh --help`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo run --release --bin fqi -- "$@"
