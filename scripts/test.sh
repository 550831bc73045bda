#!/usr/bin/env bash
# Set up .venv if needed, then run every test (service suites and system tests).
# Extra arguments go to pytest, e.g. scripts/test.sh -k regress
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
.venv/bin/python -m pytest "$@"
code=$?
if [ "$code" -eq 5 ]; then
  echo "test: pytest collected no tests: that is a failure here" >&2
  exit 1
fi
exit "$code"
