#!/usr/bin/env bash
# Regenerates the shipped perception weights (src/snowlane/perception/weights/) from scratch:
# the dataset, the desnowing network, then the centreline DCNN (trained on raw and desnowed frames).
# About 12 minutes on 2 CPU cores.
set -euo pipefail
SNOWLANE=${SNOWLANE:-.venv/bin/snowlane}
W=src/snowlane/perception/weights
$SNOWLANE perception dataset --out runs/perception/dataset
$SNOWLANE perception train desnow --dataset runs/perception/dataset --out runs/perception/desnow \
  --steps 1500 --eval-every 250
cp runs/perception/desnow/desnow.pt $W/desnow.pt
cp runs/perception/desnow/config.json $W/desnow.config.json
$SNOWLANE perception train centerline --dataset runs/perception/dataset --out runs/perception/centerline \
  --desnow-weights $W/desnow.pt --steps 6000
cp runs/perception/centerline/centerline.pt $W/centerline.pt
cp runs/perception/centerline/config.json $W/centerline.config.json
$SNOWLANE perception eval --dataset runs/perception/dataset --figure docs/perception_samples.png --json \
  > runs/perception/eval.json
