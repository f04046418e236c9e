#!/usr/bin/env bash
# The controllers driven by the car's own stack (`snowlane eval --inputs car`) on the 10 tatami routes of
# docs/transfer.md (session 32): jetracer-tatami with the adapted perception (W, CAM: `fine-tune perception` and
# `camera calibrate` outputs), twin with the twin's own. Usage: W=... CAM=... OUT=runs/car scripts/car_eval.sh
set -euo pipefail
OUT=${OUT:-runs/car}; W=${W:?adapted centreline weights}; CAM=${CAM:?camera calibration}
mkdir -p "$OUT"
for P in stanley ar-rdpg-car ar-rdpg ar-cadpg ddpg-car; do
  snowlane eval "$P" --inputs car --reality jetracer-tatami --routes 10 --max-route-s 30 --no-desnow \
    --centerline-weights "$W" --camera-calibration "$CAM" --workers 1 --json > "$OUT/tatami-$P.json"
  snowlane eval "$P" --inputs car --reality twin --routes 10 --max-route-s 30 --no-desnow --workers 1 --json \
    > "$OUT/twin-$P.json"
done
for f in "$OUT"/*.json; do
  python -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[1], r['departures'], round(r['departures_per_km'], 1), round(r['rmse_m'], 4))" "$f"
done
