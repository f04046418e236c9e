#!/usr/bin/env bash
# AR-CADPG that sees: its visual layers fitted first to the road 60 000 frames show (10 epochs), then fixed while the
# shipped AR-CADPG recipe trains the rest (`snowlane train ar-cadpg --pretrain-road 60000`; agents/pretrain.py).
# Usage: scripts/train_road_policies.sh SEED [OUT [EXTRA...]]   (OUT default runs/train/ar-cadpg-road-sSEED; EXTRA: more
# train flags). ~6 min of pretraining and ~15 min of RL here with another run beside it.
# --cached-shifts 0: the shipped ar-cadpg-road was trained before the replay cached the fixed features, and this
# keeps its updates bit for bit (pass --cached-shifts 4 after it for the ~3x faster cached updates).
set -euo pipefail
cd "$(dirname "$0")/.."
seed=$1 out=${2:-runs/train/ar-cadpg-road-s$1}
shift $(( $# < 2 ? $# : 2 ))
.venv/bin/snowlane train ar-cadpg --steps 40000 --eval-every 2500 --eval-episodes 5 --actor-lr 1e-4 --critic-lr 1e-3 \
  --batch-size 32 --seed "$seed" --pretrain-road 60000 --pretrain-epochs 10 --cached-shifts 0 --out "$out" --no-progress "$@"
