#!/usr/bin/env bash
# The main job (README): set up this machine and the Python side (the default features are
# EfficientNet-Lite0's, served by vservo's torch sidecar from .venv), then run the full FQI
# pipeline with defaults. Extra arguments go to the `fqi` binary, e.g. `bash scripts/run.sh
# --help` or `bash scripts/run.sh --features pixels`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The `fqi` binary builds in the background while the venv installs (pip waits on the
# network, cargo on the CPU); the wheel's build then waits for cargo's lock and reuses the
# dependencies it compiled (vs-cli names the wheel's feature set: one build of them, not two).
build_log="$(mktemp)"
cargo build --release --bin fqi >"$build_log" 2>&1 &
build_pid=$!
# If the venv's setup fails, the build is not left running.
trap 'kill "$build_pid" 2>/dev/null || true; rm -f "$build_log"' EXIT
# The default features run on torch: ask for the venv's torch tier (VSERVO_TORCH=0 for
# --features pixels or onnx:FILE on a small disk).
VSERVO_TORCH="${VSERVO_TORCH:-1}" bash scripts/setup-python.sh
if ! wait "$build_pid"; then
  cat "$build_log" >&2
  echo "run: the fqi binary did not build (cargo's errors above)" >&2
  exit 1
fi
echo "run: fqi built, venv and wheel ready (${SECONDS} s)"
export VSERVO_PYTHON="$PWD/.venv/bin/python"
# Mesa's window-system probing complains on stderr when this is unset; give it a private dir.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/vservo-runtime-$(id -u)}"
mkdir -p -m 700 "$XDG_RUNTIME_DIR"
cargo run --release --bin fqi -- "$@"
