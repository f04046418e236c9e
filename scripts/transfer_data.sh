#!/usr/bin/env bash
# The recordings behind docs/transfer.md: five minutes of an emulated driver with the identification
# signal on jetracer-tatami and three random realities (about 2-3 min wall each on 2 cores), then the
# identification accuracy table.  Usage: scripts/transfer_data.sh [MINUTES]
set -euo pipefail
M=${1:-5}
S=.venv/bin/snowlane
$S record --reality jetracer-tatami --manual --excite --no-desnow --minutes "$M" --out runs/rec-tatami --no-progress
for s in 1 2 3; do
  $S record --reality random:$s --manual --excite --no-desnow --minutes "$M" --out runs/rec-r$s --no-progress
done
.venv/bin/python scripts/identify_accuracy.py runs/acc runs/rec-tatami=jetracer-tatami runs/rec-r1=random:1 \
  runs/rec-r2=random:2 runs/rec-r3=random:3 --minutes 2,5
.venv/bin/snowlane identify runs/rec-tatami --out runs/calibrated.json
