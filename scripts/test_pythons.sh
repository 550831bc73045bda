#!/usr/bin/env bash
# The runtime's unit tests (messages, config flags, KPIs, terrain plane) on Python 3.12 and
# 3.13 too, each in a venv of its own with the runtime's dependencies (constraints.txt).
# The venvs are kept in $SBIP_PY_CACHE (default ~/.cache/sbip-pythons), rebuilt only when
# pyproject.toml or constraints.txt change: a first build costs minutes (downloads and
# wheels), a later run only the tests (about 15 s each on an idle machine).
# An interpreter that is not installed (pyenv) is skipped with a line that says so.
set -uo pipefail
cd "$(dirname "$0")/.."
cache=${SBIP_PY_CACHE:-$HOME/.cache/sbip-pythons}
tests=(tests/test_messages.py tests/test_kpi.py tests/test_args.py tests/test_plane.py)
want=$(cat pyproject.toml constraints.txt | sha1sum | cut -d' ' -f1)
code=0
for minor in 3.12 3.13; do
  py=$(ls -d "$HOME"/.pyenv/versions/"$minor".*/bin/python 2>/dev/null | sort -V | tail -1)
  [ -z "$py" ] && py=$(command -v "python$minor" || true)
  if [ -z "$py" ]; then
    echo "pythons: no Python $minor here (pyenv install $minor): skipped"
    continue
  fi
  venv=$cache/venv-$minor
  if [ "$(cat "$venv/.sbip-deps" 2>/dev/null)" != "$want" ]; then
    start=$(date +%s)
    rm -rf "$venv"
    "$py" -m venv "$venv" || { code=1; continue; }
    "$venv/bin/python" -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))' > "$venv/requirements.txt"
    "$venv/bin/python" -m pip install -q -c constraints.txt -r "$venv/requirements.txt" \
      pytest pytest-timeout hypothesis 2>&1 | grep -v "^\[notice\]\|^WARNING: Location" || true
    echo "$want" > "$venv/.sbip-deps"
    echo "pythons: built the $minor venv in $(( $(date +%s) - start )) s"
  fi
  start=$(date +%s)
  PYTHONPATH=$PWD/src "$venv/bin/python" -m pytest -q -p no:cacheprovider "${tests[@]}" \
    || code=1
  echo "pythons: $("$venv/bin/python" --version) tests in $(( $(date +%s) - start )) s"
done
exit $code
