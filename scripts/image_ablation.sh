#!/usr/bin/env bash
# Does an image policy use its camera? Table II's 50 routes with its camera, a black image, a shuffled image, and
# the camera with d and phi hidden (the image and the speed alone); one JSON per run in OUT.
# Usage: scripts/image_ablation.sh POLICY [OUT [EXTRA...]]   (POLICY: ar-cadpg or a checkpoint; EXTRA: more eval
# flags, e.g. --reality jetracer-stock)
set -euo pipefail
cd "$(dirname "$0")/.."
policy=$1
out=${2:-runs/ablation/$(basename "$(dirname "$policy")")-$(basename "$policy" .pt)}
shift $(( $# < 2 ? $# : 2 ))
mkdir -p "$out"
for v in "camera" "black" "shuffled"; do
  .venv/bin/snowlane eval "$policy" --routes 50 --image "$v" --json "$@" > "$out/$v.json"
done
.venv/bin/snowlane eval "$policy" --routes 50 --hide-kinematics --json "$@" > "$out/camera-no-kinematics.json"
.venv/bin/python - "$out" <<'PY'
import json, sys
from pathlib import Path
for f in ("camera", "black", "shuffled", "camera-no-kinematics"):
    d = json.loads((Path(sys.argv[1]) / f"{f}.json").read_text())
    lo, hi = d["ci95"]["nrmse"]
    print(f"| {f} | {d['rmse_m']:.4f} | {d['nrmse']:.3f} [{lo:.3f}, {hi:.3f}] | {d['departures']} ({d['departures_per_km']:.1f}) | "
          f"{d['stalls']} | {d['completion']:.3f} |")
PY
