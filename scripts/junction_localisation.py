"""Along-track error at junction entry and departures, with and without the car's along-track localiser.

Runs the HIL session in process (``hil.twin.run_inprocess``: the same codecs and car stack as a lock-step
Zenoh session, which is bit for bit the same run) and compares, at every frame where the true car enters a
junction, the arc length the car believes (its map projection) with the true one (from the twin's truth,
used only here, for scoring).

    python scripts/junction_localisation.py --seeds 700000000,700000001,700000002,700000003 --duration-s 60 \
        --town alder --out runs/junction.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from snowlane.hil.car import CarNodeConfig, build_stack
from snowlane.hil.twin import TwinConfig, TwinCore, run_inprocess


def session(town: str, seed: int, duration_s: float, policy: str, along_track: bool) -> dict:
    core = TwinCore(TwinConfig(town=town, seed=seed, duration_s=duration_s))
    stack = build_stack(CarNodeConfig(policy=policy))
    stack.map_aid.along_track = along_track
    errors, state = [], {"inside": None, "episode": -1, "at_frame": None}

    def after(truth, frame, stamp, coef, st):
        aid = st.map_aid
        if core.episode != state["episode"]:  # a new route: its first frame starts the bookkeeping
            state.update(inside=None, episode=core.episode, at_frame=None)
            return
        at_frame, state["at_frame"] = state["at_frame"], (truth["x"], truth["y"])  # where the car was at this frame
        if aid.map is None or at_frame is None:
            return
        track = aid.map
        k_true = int(np.argmin(np.hypot(track.xy[:, 0] - at_frame[0], track.xy[:, 1] - at_frame[1])))
        inside = bool(track.junction[k_true])
        if inside and state["inside"] is False:
            errors.append(float(track.s[track.index] - track.s[k_true]))  # what the car used at this frame
        state["inside"] = inside

    steps = int(round(duration_s / core.dt))
    t0 = time.monotonic()
    run_inprocess(core, stack, steps, after_step=after)
    s = core.summary()
    core.close()
    return {"town": town, "seed": seed, "along_track": along_track, "departures": s["departures"],
            "departures_at_junctions": s["departures_at_junctions"], "distance_m": s["distance_m"],
            "rmse_m": s["rmse_m"], "junction_entries": len(errors), "along_error_m": errors,
            "wall_s": time.monotonic() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="700000000,700000001,700000002,700000003")
    ap.add_argument("--town", default="alder")
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--policy", default="ar-cadpg")
    ap.add_argument("--variants", default="on,off", help="along-track localiser on, off, or both")
    ap.add_argument("--out", default="runs/junction.json")
    a = ap.parse_args()
    rows = []
    for variant in a.variants.split(","):
        for seed in (int(s) for s in a.seeds.split(",")):
            r = session(a.town, seed, a.duration_s, a.policy, variant == "on")
            rows.append(r)
            e = np.abs(r["along_error_m"])
            print(f"{variant:3s} {a.town} {seed}: departures {r['departures']} ({r['departures_at_junctions']} at "
                  f"junctions), {r['distance_m']:.1f} m, entries {len(e)}, |along error| p50 "
                  f"{np.median(e) if len(e) else float('nan'):.3f} max {e.max() if len(e) else float('nan'):.3f} m, "
                  f"{r['wall_s']:.0f} s", flush=True)
    summary = {}
    for variant in a.variants.split(","):
        rs = [r for r in rows if r["along_track"] == (variant == "on")]
        e = np.abs(np.concatenate([r["along_error_m"] for r in rs])) if rs else np.zeros(0)
        summary[variant] = {"departures": sum(r["departures"] for r in rs),
                            "departures_at_junctions": sum(r["departures_at_junctions"] for r in rs),
                            "distance_m": sum(r["distance_m"] for r in rs), "junction_entries": int(len(e)),
                            "along_error_p50_m": float(np.percentile(e, 50)) if len(e) else None,
                            "along_error_p95_m": float(np.percentile(e, 95)) if len(e) else None}
        print(variant, json.dumps(summary[variant]))
    with open(a.out, "w") as f:
        json.dump({"args": vars(a), "summary": summary, "sessions": rows}, f, indent=1)


if __name__ == "__main__":
    main()
