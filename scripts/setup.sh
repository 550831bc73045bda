#!/usr/bin/env bash
# Create .venv at the repository root if missing and install the stack into it (editable).
# Idempotent: a second run only checks that everything is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 python3; do
    if command -v "$c" >/dev/null 2>&1; then PY=$c; break; fi
  done
fi
[ -n "$PY" ] || { echo "setup: no python3.11 or python3 found" >&2; exit 1; }
"$PY" -c 'import sys; assert sys.version_info >= (3, 11), "Python >= 3.11 required"'
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PY" --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.sbip-installed
want=$(cat pyproject.toml services/*/pyproject.toml constraints.txt | sha1sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing the stack into .venv"
  .venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
  # constraints.txt: the versions the tests pass with (scripts/lock.py regenerates it).
  .venv/bin/python -m pip install -q -c constraints.txt -e ".[model,plots,dev,cluster]" \
    -e services/sim -e services/estimator -e services/planner -e services/wbc -e services/state \
    2>&1 | grep -v "^WARNING: Location" || true
  .venv/bin/python -c "import sbip, sbip_sim, sbip_wbc, sbip_planner, sbip_estimator, sbip_state" \
    || { echo "setup: install failed" >&2; exit 1; }
  echo "$want" > "$stamp"
fi
# Compiled kernels: built once per install (tens of seconds), loaded from the cache after.
.venv/bin/python -m sbip warmup >/dev/null || { echo "setup: kernel warm-up failed" >&2; exit 1; }
