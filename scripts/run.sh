#!/usr/bin/env bash
# The main job (README): set up this machine, then run the full FQI pipeline with defaults.
# Extra arguments go to the `fqi` binary, e.g. `bash scripts/run.sh --help`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Mesa's window-system probing complains on stderr when this is unset; give it a private dir.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/vservo-runtime-$(id -u)}"
mkdir -p -m 700 "$XDG_RUNTIME_DIR"
cargo run --release --bin fqi -- "$@"
