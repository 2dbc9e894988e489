#!/usr/bin/env bash
# The test command (README): set up this machine, then run the default test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

# The servo crate is what an onboard controller embeds: prove it pulls in no simulator,
# renderer, physics, Python or torch.
if cargo tree -p vs-dynamics -e normal --prefix none | grep -E '^(wgpu|rapier3d|pyo3|vs-sim|numpy) '; then
  echo "vs-dynamics must not depend on the crates listed above" >&2
  exit 1
fi

cargo test --workspace --exclude vs-py --release
