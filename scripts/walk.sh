#!/usr/bin/env bash
# The main job: set up .venv if needed, then ANYmal C trots on soft terrain (kp 2000 N/m,
# kd 100 N s/m) for 10 s with the SBIP planner and the soft WBC, recorded and scored.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
out=${1:-runs/walk.mcap}
.venv/bin/sbip up --robot anymal_c --kp 2000 --kd 100 --planner soft --wbc soft \
  --vx 0.15 --duration 10 --record "$out" --no-kpi
.venv/bin/sbip kpi "$out" --status
