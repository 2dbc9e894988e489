#!/usr/bin/env bash
# Idempotent Python setup: the project venv (.venv, or $VSERVO_VENV), then the vservo wheel
# built from this checkout by maturin and installed into it.
#
# Two tiers of dependencies (pyproject.toml's extras):
#   core  : numpy, gymnasium and the extras cv, onnx, ray, test (~1.5 GB installed);
#   torch : the extras torch and rl on top (torch from PyPI brings ~5 GB of CUDA libraries).
# VSERVO_TORCH=1 installs the torch tier (what torch feature extraction and TRPO need; the
# main job, scripts/run.sh, asks for it), VSERVO_TORCH=0 leaves it out, and the default
# (auto) keeps a venv that has it, or installs it when the disk has room for it
# (VSERVO_TORCH_MIN_FREE_GB, default 16 GB free); otherwise it says so and goes on with core.
# Dependencies are installed once per venv and tier, again only when pyproject.toml changes;
# the wheel is rebuilt every time (cargo makes that incremental). pip keeps no cache: a
# second copy of torch's wheels is the disk a small machine does not have. pip byte-compiles
# what it installs: without that (--no-compile, tried 2026-12-25) pip saved 43 s of CPU, but
# the test suites, whose many fresh processes (Ray's workers, torch sidecars) compile what
# they import, ran 90 s longer.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VSERVO_VENV:-.venv}"
PY="${PYTHON:-python3}"
TORCH="${VSERVO_TORCH:-auto}"
MIN_FREE_GB="${VSERVO_TORCH_MIN_FREE_GB:-16}"
case "$TORCH" in 0 | 1 | auto) ;; *)
  echo "setup-python: VSERVO_TORCH must be 0, 1 or auto, not '$TORCH'" >&2
  exit 2
  ;;
esac
if [ ! -x "$VENV/bin/python" ]; then
  echo "setup-python: creating $VENV"
  "$PY" -m venv "$VENV"
fi
has_torch() { "$VENV/bin/python" -c "import importlib.util as u, sys; sys.exit(u.find_spec('torch') is None)" 2>/dev/null; }
if [ "$TORCH" = auto ]; then
  if has_torch; then
    TORCH=1
  else
    free_gb=$(($(df -Pk "$VENV" | awk 'NR == 2 { print $4 }') / 1024 / 1024))
    if [ "$free_gb" -ge "$MIN_FREE_GB" ]; then
      TORCH=1
    else
      TORCH=0
      echo "setup-python: NOTE: only $free_gb GB free (the torch tier needs $MIN_FREE_GB):" \
        "installing the core tier only; set VSERVO_TORCH=1 to install torch anyway"
    fi
  fi
fi
tiers=core
[ "$TORCH" = 1 ] && tiers="core torch"
stamp="$VENV/.vservo-deps"
want="$(cat pyproject.toml scripts/setup-python.sh <(echo "$tiers") | sha256sum | cut -c1-16)"
if [ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]; then
  echo "setup-python: installing the ${tiers// / + } tier(s) into $VENV (first time: a few minutes$([ "$TORCH" = 1 ] && echo ', torch is large'))"
  "$VENV/bin/python" -m pip install -q --no-cache-dir --upgrade pip
  # The dependencies and the tier's extras in pyproject.toml (not the package: built below).
  mapfile -t deps < <(TIERS="$tiers" "$VENV/bin/python" - <<'PY'
import os
import tomllib

p = tomllib.load(open("pyproject.toml", "rb"))
torch_extras = {"torch", "rl"}
with_torch = "torch" in os.environ["TIERS"].split()
deps = list(p["project"]["dependencies"]) + list(p["build-system"]["requires"])
for name, extra in p["project"]["optional-dependencies"].items():
    if with_torch or name not in torch_extras:
        deps += extra
print("\n".join(sorted(set(deps))))
PY
)
  "$VENV/bin/python" -m pip install -q --no-cache-dir "${deps[@]}"
  echo "$want" > "$stamp"
  echo "setup-python: dependencies installed (${SECONDS} s)"
fi
# torch from PyPI brings triton (GPU kernels for torch.compile; nothing here uses it). Loaded
# after Mesa's software renderer has loaded its LLVM, triton 3.9's own LLVM segfaults the
# process (measured 2026-12-20: `VecTask(1)` then `import triton`, torch 2.16.0); torch runs
# without it (it only looks for the package), so the venv does not keep it.
if "$VENV/bin/python" -c "import importlib.util as u, sys; sys.exit(u.find_spec('triton') is None)" 2>/dev/null; then
  echo "setup-python: removing triton (GPU-only; it crashes beside the software renderer)"
  "$VENV/bin/python" -m pip uninstall -y -q triton
fi
echo "setup-python: building the vservo wheel (maturin, release)"
rm -rf target/wheels
"$VENV/bin/maturin" build --release --quiet --out target/wheels >/dev/null
echo "setup-python: wheel built (${SECONDS} s)"
"$VENV/bin/python" -m pip install -q --no-cache-dir --force-reinstall --no-deps target/wheels/vservo-*.whl
"$VENV/bin/python" -c "import vservo; print('setup-python: vservo', vservo.__version__, 'in', '$VENV', '(tiers: $tiers)')"
