#!/usr/bin/env bash
# The domain-randomised policies: the shipped commands (scripts/train_policies.sh, same step budgets and
# settings) with --randomize default, so every training episode plays a reality drawn from
# snowlane.sim.reality.DEFAULT_RANGES. Copies each into src/snowlane/policies/<name>-dr.pt.
# A name ending in -car (ar-rdpg-car, ddpg-car) is the car recipe of scripts/train_car_policies.sh (its last 4
# commands in the observation, 40 000 steps then resumed to 80 000, the shipped seed) with the draws in place
# of jetracer-stock.
# Usage: scripts/train_dr_policies.sh [NAME ...]   (default: ar-rdpg ar-cadpg)
set -euo pipefail
cd "$(dirname "$0")/.."
SNOWLANE=${SNOWLANE:-.venv/bin/snowlane}
declare -A BATCH=([ddpg]=128 [ar-ddpg]=128 [ar-rdpg]=16 [ar-cadpg]=32)
declare -A CAR_SEED=([ddpg]=1 [ar-rdpg]=1)  # the seed each shipped *-car policy was trained with
for name in ${@:-ar-rdpg ar-cadpg}; do
  a=${name%-car}
  out="runs/train/$name-dr"
  args=(--eval-every 2500 --eval-episodes 5 --randomize default --actor-lr 1e-4 --critic-lr 1e-3
        --batch-size "${BATCH[$a]}" --out "$out" --no-progress)
  resume_to=0  # then resumed to this many steps, as the shipped policy was
  if [ "$a" != "$name" ]; then
    args+=(--seed "${CAR_SEED[$a]}" --action-history 4)
    resume_to=80000
  else
    args+=(--seed 0)
    if [ "$a" = ar-rdpg ]; then resume_to=60000; fi
  fi
  $SNOWLANE train "$a" --steps 40000 "${args[@]}"
  if [ "$resume_to" -gt 0 ]; then
    $SNOWLANE train "$a" --steps "$resume_to" "${args[@]}" --resume "$out/checkpoint.pt"
  fi
  mkdir -p "src/snowlane/policies/$name-dr"
  cp "$out/policy.pt" "src/snowlane/policies/$name-dr.pt"
  cp "$out/metrics.csv" "$out/config.json" "src/snowlane/policies/$name-dr/"
done
