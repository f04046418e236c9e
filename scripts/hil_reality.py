"""One in-process HIL session (the lock-step session's code path) against a reality: departures and RMSE.

    python scripts/hil_reality.py stanley --reality jetracer-tatami --seed 700000100 --duration-s 120 \
        --centerline-weights runs/s30/vC/centerline.pt --camera-calibration runs/s30/cam/camera.json
"""

from __future__ import annotations

import argparse
import json
import time

from snowlane.hil.car import CarNodeConfig, build_stack
from snowlane.hil.twin import TwinConfig, TwinCore, run_inprocess


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--reality", default="jetracer-tatami")
    ap.add_argument("--town", default="alder")
    ap.add_argument("--seed", type=int, default=700_000_100)
    ap.add_argument("--duration-s", type=float, default=120.0)
    ap.add_argument("--inputs", default="perception+map")
    ap.add_argument("--centerline-weights", default="")
    ap.add_argument("--camera-calibration", default="")
    a = ap.parse_args()
    core = TwinCore(TwinConfig(town=a.town, seed=a.seed, duration_s=a.duration_s, reality=a.reality))
    stack = build_stack(CarNodeConfig(policy=a.policy, inputs=a.inputs, centerline_weights=a.centerline_weights,
                                      camera_calibration=a.camera_calibration))
    t0 = time.monotonic()
    run_inprocess(core, stack, int(round(a.duration_s / core.dt)))
    s = core.summary()
    core.close()
    print(json.dumps({"policy": a.policy, "reality": a.reality, "town": a.town, "seed": a.seed,
                      "departures": s["departures"], "departures_at_junctions": s["departures_at_junctions"],
                      "distance_m": round(s["distance_m"], 1), "rmse_m": s["rmse_m"],
                      "refused": stack.map_aid.refused if stack.map_aid else None,
                      "wall_s": round(time.monotonic() - t0, 1)}))


if __name__ == "__main__":
    main()
