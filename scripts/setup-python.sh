#!/usr/bin/env bash
# Idempotent Python setup: the project venv (.venv, or $VSERVO_VENV) with every extra the
# test suite and the deep-feature pipeline use (torch, rl, cv, onnx, ray, test), then the
# vservo wheel built from this checkout by maturin and installed into it.
# The dependencies (torch alone is ~5 GB) are installed once per venv and reinstalled only
# when pyproject.toml changes; the wheel is rebuilt every time (cargo makes that incremental).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VSERVO_VENV:-.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "setup-python: creating $VENV"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.vservo-deps"
want="$(cat pyproject.toml scripts/setup-python.sh | sha256sum | cut -c1-16)"
if [ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]; then
  echo "setup-python: installing dependencies into $VENV (first time: a few minutes, torch is large)"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  # Every dependency and extra listed in pyproject.toml (not the package itself: built below).
  mapfile -t deps < <("$VENV/bin/python" - <<'PY'
import tomllib
p = tomllib.load(open("pyproject.toml", "rb"))
deps = list(p["project"]["dependencies"]) + list(p["build-system"]["requires"])
for extra in p["project"]["optional-dependencies"].values():
    deps += extra
print("\n".join(sorted(set(deps))))
PY
)
  "$VENV/bin/python" -m pip install -q "${deps[@]}"
  echo "$want" > "$stamp"
fi
echo "setup-python: building the vservo wheel (maturin, release)"
rm -rf target/wheels
"$VENV/bin/maturin" build --release --quiet --out target/wheels >/dev/null
"$VENV/bin/python" -m pip install -q --force-reinstall --no-deps target/wheels/vservo-*.whl
"$VENV/bin/python" -c "import vservo; print('setup-python: vservo', vservo.__version__, 'in', '$VENV')"
