#!/usr/bin/env bash
# Regenerate the shipped policies: train each algorithm on the twin (mu 0.6, heavy snow, all four
# towns) and copy its best validation checkpoint, exported policy-only, into src/snowlane/policies/.
# Usage: scripts/train_policies.sh [ALGO ...]   (default: all four; run them in parallel with &)
set -euo pipefail
cd "$(dirname "$0")/.."
SNOWLANE=.venv/bin/snowlane
declare -A BATCH=([ddpg]=128 [ar-ddpg]=128 [ar-rdpg]=16 [ar-cadpg]=32)
for algo in "${@:-ddpg ar-ddpg ar-rdpg ar-cadpg}"; do
  for a in $algo; do
    $SNOWLANE train "$a" --steps 40000 --eval-every 2500 --eval-episodes 5 \
      --actor-lr 1e-4 --critic-lr 1e-3 --batch-size "${BATCH[$a]}" --seed 0 --out "runs/train/$a" --no-progress
    if [ "$a" = ar-rdpg ]; then  # the shipped AR-RDPG was resumed for 20k more steps
      $SNOWLANE train "$a" --steps 60000 --eval-every 2500 --eval-episodes 5 --actor-lr 1e-4 --critic-lr 1e-3 \
        --batch-size "${BATCH[$a]}" --seed 0 --out "runs/train/$a" --resume "runs/train/$a/checkpoint.pt" --no-progress
    fi
    mkdir -p "src/snowlane/policies/$a"
    cp "runs/train/$a/policy.pt" "src/snowlane/policies/$a.pt"
    cp "runs/train/$a/metrics.csv" "runs/train/$a/config.json" "src/snowlane/policies/$a/"
  done
done
