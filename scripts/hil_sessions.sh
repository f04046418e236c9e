#!/usr/bin/env bash
# Five-minute HIL sessions, perception + AR-CADPG, on alder and on an unseen random town, three seeds each:
# real time, then lock-step, then one real-time session with a CPU hog beside it. JSON summaries into
# runs/hil300/ (OUT=...); scripts/hil_table.py makes the table.
#   [SNOWLANE=.venv/bin/snowlane] [OUT=runs/hil300] scripts/hil_sessions.sh [DURATION_S]
set -euo pipefail
cd "$(dirname "$0")/.."
D=${1:-300}
OUT=${OUT:-runs/hil300}
mkdir -p "$OUT"
S=${SNOWLANE:-.venv/bin/snowlane}
for clock in realtime lockstep; do
  for town in alder random:424242; do
    for seed in 700000100 700000101 700000102; do
      name="${town/:/-}-$seed-$clock"
      $S hil session --policy ar-cadpg --town "$town" --seed "$seed" --duration-s "$D" --clock "$clock" --json \
        > "$OUT/$name.json" 2> "$OUT/$name.log" || echo "$name failed"
    done
  done
done
yes > /dev/null & HOG=$!
$S hil session --policy ar-cadpg --town alder --seed 700000100 --duration-s "$D" --clock realtime --json \
  > "$OUT/alder-700000100-realtime-hog.json" 2> "$OUT/alder-700000100-realtime-hog.log" || echo "hog session failed"
kill $HOG
