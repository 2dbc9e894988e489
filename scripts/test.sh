#!/usr/bin/env bash
# The test command (README): set up this machine, then run the default test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Mesa's window-system probing complains on stderr when this is unset; give it a private dir.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/vservo-runtime-$(id -u)}"
mkdir -p -m 700 "$XDG_RUNTIME_DIR"

# (tests/dependencies.rs in vs-dynamics proves the servo crate pulls in no simulator,
# renderer, physics, Python or torch.)
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
cargo test --workspace --exclude vs-py --release 2>&1 | tee "$log"

# One closing line for the whole suite (cargo prints one per test binary, doc tests last).
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i) ~ /^passed/) p += $(i-1); if ($(i) ~ /^failed/) f += $(i-1) } }
     END { printf "vservo: %d passed, %d failed\n", p, f }' "$log"
