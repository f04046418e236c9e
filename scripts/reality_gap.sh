#!/usr/bin/env bash
# The sim->real gap table: every shipped controller on the car's inputs (perceived centreline, the map
# inside junctions) under the twin profile and under a reality profile. Writes runs/gap/<profile>/<policy>.json;
# scripts/gap_table.py turns them into the README's table.
#   [MAX_S=30] [POLICIES="..."] [OUT=runs/gap] [EVAL_ARGS=--no-desnow] scripts/reality_gap.sh [ROUTES] [WORKERS] [PROFILE ...]
#   (MAX_S: seconds a route may last; POLICIES: default the six shipped controllers, e.g. "ar-rdpg-dr ar-cadpg-dr")
set -euo pipefail
cd "$(dirname "$0")/.."
SNOWLANE=${SNOWLANE:-.venv/bin/snowlane}
ROUTES=${1:-10}
WORKERS=${2:-0}
MAX_S=${MAX_S:-30}
OUT=${OUT:-runs/gap}
shift 2 || true
PROFILES=${*:-twin jetracer-tatami}
for profile in $PROFILES; do
  mkdir -p "$OUT/$profile"
  for policy in ${POLICIES:-stanley pure-pursuit ddpg ar-ddpg ar-rdpg ar-cadpg}; do
    out="$OUT/$profile/$policy.json"
    [ -s "$out" ] && continue
    $SNOWLANE eval "$policy" --routes "$ROUTES" --workers "$WORKERS" --inputs perceived+map --reality "$profile" \
      --max-route-s "$MAX_S" ${EVAL_ARGS:-} \
      --per-route --json > "$out.tmp" && mv "$out.tmp" "$out"
    echo "$profile $policy done $(date +%T)"
  done
done
