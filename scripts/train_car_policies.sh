#!/usr/bin/env bash
# Train policies through the car's actuators, reading their last commands: `snowlane train ALGO --reality
# jetracer-stock --action-history 4` (the stock JetRacer's 80 ms dead time, servo and ESC lags, play and mis-trim
# in every training and validation episode), 40 000 steps, then resumed to 80 000 (a resumed run refills its
# replay with 1 000 random steps and draws fresh episode seeds, so this two-stage recipe is what repeats a run).
# Usage: scripts/train_car_policies.sh ALGO SEED [OUT [EXTRA...]]   (OUT default runs/train/ALGO-car-sSEED; EXTRA: more
# train flags, e.g. --inputs perceived+map)
set -euo pipefail
cd "$(dirname "$0")/.."
SNOWLANE=.venv/bin/snowlane
declare -A BATCH=([ddpg]=128 [ar-ddpg]=128 [ar-rdpg]=16 [ar-cadpg]=32)
algo=$1 seed=$2 out=${3:-runs/train/$1-car-s$2}
shift $(( $# < 3 ? $# : 3 ))
args=(--eval-every 2500 --eval-episodes 5 --actor-lr 1e-4 --critic-lr 1e-3 --batch-size "${BATCH[$algo]}"
      --seed "$seed" --reality jetracer-stock --action-history 4 --out "$out" --no-progress "$@")
$SNOWLANE train "$algo" --steps 40000 "${args[@]}"
$SNOWLANE train "$algo" --steps 80000 "${args[@]}" --resume "$out/checkpoint.pt"
