#!/usr/bin/env bash
# The domain-randomised policies: the shipped commands (scripts/train_policies.sh, same step budgets and
# settings) with --randomize default, so every training episode plays a reality drawn from
# snowlane.sim.reality.DEFAULT_RANGES. Copies each into src/snowlane/policies/<algo>-dr.pt.
# Usage: scripts/train_dr_policies.sh [ALGO ...]   (default: ar-rdpg ar-cadpg)
set -euo pipefail
cd "$(dirname "$0")/.."
SNOWLANE=${SNOWLANE:-.venv/bin/snowlane}
declare -A BATCH=([ddpg]=128 [ar-ddpg]=128 [ar-rdpg]=16 [ar-cadpg]=32)
for a in ${@:-ar-rdpg ar-cadpg}; do
  out="runs/train/$a-dr"
  $SNOWLANE train "$a" --steps 40000 --eval-every 2500 --eval-episodes 5 --randomize default \
    --actor-lr 1e-4 --critic-lr 1e-3 --batch-size "${BATCH[$a]}" --seed 0 --out "$out" --no-progress
  if [ "$a" = ar-rdpg ]; then  # as the shipped AR-RDPG: resumed for 20k more steps
    $SNOWLANE train "$a" --steps 60000 --eval-every 2500 --eval-episodes 5 --randomize default --actor-lr 1e-4 \
      --critic-lr 1e-3 --batch-size "${BATCH[$a]}" --seed 0 --out "$out" --resume "$out/checkpoint.pt" --no-progress
  fi
  mkdir -p "src/snowlane/policies/$a-dr"
  cp "$out/policy.pt" "src/snowlane/policies/$a-dr.pt"
  cp "$out/metrics.csv" "$out/config.json" "src/snowlane/policies/$a-dr/"
done
