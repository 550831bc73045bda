#!/usr/bin/env bash
# Re-create the golden recordings of the replay regression tests (tests/golden/*.mcap).
#
# Each is a 2 s lockstep run of the whole stack (sbip up: sim, estimator, planner, wbc,
# recorder as separate processes), small enough for the repository (< 1 MB each).
# After changing a service on purpose, re-create them and check the new behaviour:
#   tools/make_goldens.sh            # all four
#   tools/make_goldens.sh solo12_soft  # one
#   .venv/bin/sbip regress tests/golden/solo12_soft.mcap --service wbc
# Environment: SBIP (the sbip command, default .venv/bin/sbip), BASE_PORT (default 7600).
set -euo pipefail
cd "$(dirname "$0")/.."
SBIP=${SBIP:-.venv/bin/sbip}
BASE_PORT=${BASE_PORT:-7600}
OUT=tests/golden

declare -A RUNS=(
  # ANYmal C, soft contact WBC + soft planner (SC+SP) on the paper's kp 2000, kd 100 terrain.
  [anymal_soft]="--robot anymal_c --terrain soft_anymal --kp 2000 --kd 100 --wbc soft --planner soft"
  # ANYmal C, rigid contact WBC + LIP planner (RC+RP) on rigid ground.
  [anymal_rigid]="--robot anymal_c --terrain rigid --wbc rigid --planner rigid"
  # SOLO12, SC+SP on soft_solo (kp 400, kd 15).
  [solo12_soft]="--robot solo12 --terrain soft_solo --wbc soft --planner soft"
  # SOLO12, RC+RP on rigid ground.
  [solo12_rigid]="--robot solo12 --terrain rigid --wbc rigid --planner rigid"
  # ANYmal C SC+SP on soft ground with sensor noise, fed by the state estimator
  # (--state-source estimate): sbip regress ... --service state (and the controllers).
  [anymal_soft_state]="--robot anymal_c --terrain soft_anymal --wbc soft --planner soft --noise --seed 1 --state-source estimate"
)

names=("$@")
[ ${#names[@]} -eq 0 ] && names=(anymal_soft anymal_rigid solo12_soft solo12_rigid anymal_soft_state)
mkdir -p "$OUT"
for name in "${names[@]}"; do
  flags=${RUNS[$name]:?unknown golden $name (known: ${!RUNS[*]})}
  rm -f "$OUT/$name.mcap"
  # shellcheck disable=SC2086  # flags are words on purpose
  "$SBIP" up $flags --duration 2 --record "$OUT/$name.mcap" --log-dir "/tmp/sbip-golden-$name.logs" \
    --base-port "$BASE_PORT" --no-kpi
  echo "$OUT/$name.mcap: $(stat -c %s "$OUT/$name.mcap") bytes"
done
