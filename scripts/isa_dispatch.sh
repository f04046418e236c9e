#!/usr/bin/env bash
# Does a library's CPU dispatch move the lock-step demo? The 60 s demo under each library's instruction-set
# switch, one at a time; prints distance and RMSE (docs/hil.md, "Measured").
# Usage: scripts/isa_dispatch.sh
set -euo pipefail
cd "$(dirname "$0")/.."
run() {
  name=$1; shift
  r=$(env "$@" .venv/bin/snowlane demo --duration-s 60 --out "runs/isa-$name" --json 2>/dev/null | tail -1 |
      .venv/bin/python -c "import json, sys; d = json.loads(sys.stdin.read()); print(repr(d['distance_m']), repr(d['rmse_m']))")
  echo "$name $r"
}
run base X=1
run openblas OPENBLAS_CORETYPE=Haswell
run numpy NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL"
run opencv OPENCV_CPU_DISABLE=AVX512_SKX,AVX512_CLX,AVX512_ICL
run onednn ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2
