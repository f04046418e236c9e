#!/usr/bin/env bash
# Which of jetracer-tatami's effects cause the gap: Stanley on the car's inputs under the twin with one
# group of effects switched on (scripts/gap_table.py ablation-profiles), ROUTES routes each.
#   [MAX_S=30] [OUT=runs/gap/ablation] [EVAL_ARGS=--no-desnow] scripts/reality_ablation.sh [ROUTES] [WORKERS] [CONTROLLER]
#   (EVAL_ARGS: more arguments of snowlane eval, e.g. --no-desnow for the car's pipeline)
set -euo pipefail
cd "$(dirname "$0")/.."
SNOWLANE=${SNOWLANE:-.venv/bin/snowlane}
ROUTES=${1:-10}
WORKERS=${2:-0}
POLICY=${3:-stanley}
MAX_S=${MAX_S:-30}
OUT=${OUT:-runs/gap/ablation}
.venv/bin/python scripts/gap_table.py ablation-profiles runs/gap/ablation-profiles > /dev/null
for f in runs/gap/ablation-profiles/*.json; do
  name=$(basename "$f" .json)
  mkdir -p "$OUT/only-$name"
  out="$OUT/only-$name/$POLICY.json"
  [ -s "$out" ] && continue
  $SNOWLANE eval "$POLICY" --routes "$ROUTES" --workers "$WORKERS" --inputs perceived+map --reality "$f" \
    --max-route-s "$MAX_S" ${EVAL_ARGS:-} --per-route --json > "$out.tmp" && mv "$out.tmp" "$out"
  echo "$name done $(date +%T)"
done
