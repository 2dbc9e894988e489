#!/usr/bin/env bash
# The test command (README): set up this machine and the project venv, then run the Rust
# tests and the Python tests, and print one closing line that counts both.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
echo "test: machine set up (${SECONDS} s)"
# Mesa's window-system probing complains on stderr when this is unset; give it a private dir.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/vservo-runtime-$(id -u)}"
mkdir -p -m 700 "$XDG_RUNTIME_DIR"

# The Rust test build runs in the background while the venv installs (pip waits on the
# network, cargo on the CPU); the wheel's build then waits for cargo's lock and reuses the
# dependencies it compiled (one build of wgpu, rapier, ort and friends, not two).
build_log="$(mktemp)"
(cargo test --workspace --exclude vs-py --release --no-run && echo "test: (background) Rust test build done (${SECONDS} s)") >"$build_log" 2>&1 &
build_pid=$!
# The venv (.venv: gymnasium, OpenCV, ONNX, Ray and, where the disk has room, torch and SB3;
# reused while pyproject.toml is unchanged) and the wheel built from this checkout. The Rust
# tests of ONNX Runtime and of the torch sidecar use it.
bash scripts/setup-python.sh
echo "test: venv and wheel ready (${SECONDS} s)"
# Without the torch tier (a small disk, or VSERVO_TORCH=0) its tests are reported as
# skipped, never passed: the Rust ones are all named needs_torch_*, the Python modules skip.
torch_skip=()
skipped_note=""
if ! .venv/bin/python -c "import torch, sb3_contrib" 2>/dev/null; then
  torch_skip=(--skip needs_torch_)
  export VSERVO_SKIP_TIERS=torch
  skipped_note="; the torch tier was not installed, its tests skipped"
  echo "test: NOTE: the venv has no torch tier: its Rust and Python tests are skipped"
fi
build_rc=0
wait "$build_pid" || build_rc=$?
grep '^test: (background)' "$build_log" || true
echo "test: Rust test build finished (exit $build_rc, ${SECONDS} s; its errors, if any, follow from cargo test)"
rm -f "$build_log"
export VSERVO_PYTHON="$PWD/.venv/bin/python"
export VSERVO_REQUIRE_PYTHON=1

rust_log="$(mktemp)"
py_log="$(mktemp)"
trap 'rm -f "$rust_log" "$py_log"' EXIT
set +e
# (tests/dependencies.rs in vs-dynamics proves the servo crate pulls in no simulator,
# renderer, physics, Python or torch; tests/architecture.rs that the crates layer one way.)
# --no-fail-fast: every test binary runs and is counted, whichever fails first.
# --include-ignored: the tests that need the venv are #[ignore = "needs VSERVO_PYTHON"] so
# that a plain `cargo test` lists them as skipped; here the venv exists, so they run. (The
# one other ignored test, write_sample_pngs, writes images for a human and checks nothing.)
#
# The two suites run side by side (each in the background, its log printed when it ends): on
# 2 cores neither keeps both busy alone (they wait on the Python, torch and renderer processes
# they start), and the Python suite needs nothing of the Rust one but the binaries just built.
cargo test --workspace --exclude vs-py --release --no-fail-fast -- --include-ignored --skip write_sample_pngs \
  "${torch_skip[@]}" >"$rust_log" 2>&1 &
rust_pid=$!
.venv/bin/python -m pytest -q --durations=10 python/tests >"$py_log" 2>&1 &
py_pid=$!
echo "test: the Rust and the Python suites run side by side (${SECONDS} s); their logs follow as each ends"
wait "$rust_pid"
rust_rc=$?
cat "$rust_log"
echo "test: Rust tests done (${SECONDS} s)"
wait "$py_pid"
py_rc=$?
cat "$py_log"
echo "test: Python tests done (${SECONDS} s)"
set -e

# One closing line for the whole suite (cargo prints one line per test binary, pytest one).
rust=$(awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i) ~ /^passed/) p += $(i-1); if ($(i) ~ /^failed/) f += $(i-1) } }
     END { printf "%d %d", p, f }' "$rust_log")
py=$(tail -n 1 "$py_log" | awk '{ for (i = 2; i <= NF; i++) { if ($(i) ~ /^passed/) p += $(i-1); if ($(i) ~ /^(failed|errors?)/) f += $(i-1) } }
     END { printf "%d %d", p, f }')
read -r rp rf <<<"$rust"
read -r pp pf <<<"$py"
# A test binary that failed to build prints no result line: count it as a failure.
[ "$rust_rc" -ne 0 ] && [ "$rf" -eq 0 ] && rf=1
[ "$py_rc" -ne 0 ] && [ "$pf" -eq 0 ] && pf=1
echo "vservo: $((rp + pp)) passed, $((rf + pf)) failed (Rust $rp passed, $rf failed; Python $pp passed, $pf failed$skipped_note)"
[ $((rf + pf)) -eq 0 ]
