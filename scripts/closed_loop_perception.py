"""Where the car's perception errs while it drives: perceived minus true lateral offset, by road curvature and by
how far off centre the car truly is, on the evaluation's routes of a reality (the truth read here, for scoring only).

Usage: python scripts/closed_loop_perception.py [--policy stanley] [--reality jetracer-tatami] [--routes 10]
       [--centerline-weights W.pt] [--camera-calibration CAL] [--max-route-s 30] [--out rows.json]

It drives as `snowlane eval POLICY --inputs perceived+map --no-desnow` does (the map inside junctions, which are left
out of the figures) and prints, per band, the mean and RMS offset error and the gain (the slope of the error against
the true offset: 0 a perception that follows the car's offset, -1 one that always reports the car centred). The last
``--tail-s`` seconds of a route that ends in a departure (the car leaving the lane, offsets of 10-20 cm that no
frame of a lane-keeping drive shows) are left out of the bands and summarised apart as ``leaving``: with them in, a
handful of frames decide the slope.
"""

import argparse
import json

import numpy as np

from snowlane.agents.registry import make_policy
from snowlane.eval.protocol import EVALUATION_SEED_BASE, EvalConfig
from snowlane.sim.env import LaneKeepingEnv

CURVES = {"right curves": (-np.inf, -0.3), "straight-ish": (-0.3, 0.3), "left curves": (0.3, np.inf)}
"""Route curvature at the car (1/m; < 0 bending right)."""


def drive(policy: str, route: int, a) -> np.ndarray:
    """(steps, 5): true offset, perceived offset, curvature, in a junction, departed (last row)."""
    cfg = EvalConfig()
    towns = [t.strip() for t in cfg.towns.split(",")]
    env = LaneKeepingEnv(observation="perceived", town=towns[route % len(towns)], friction=cfg.friction, snow=cfg.snow,
                         hidden_markers=cfg.hidden_markers, max_episode_s=a.max_route_s, map_in_junctions=True,
                         reality=a.reality, camera_calibration=a.camera_calibration,
                         centerline_weights=a.centerline_weights, desnow=False)
    pol = make_policy(policy)
    obs, info = env.reset(seed=EVALUATION_SEED_BASE + route)
    if hasattr(pol, "reset"):
        pol.reset()
    rows = []
    while True:
        obs, _, term, trunc, info = env.step(pol(obs))
        rows.append([info["lateral_error_m"], float(obs[0]), info["curvature"], float(env._in_junction())])
        if term or trunc:
            break
    env.close()
    return np.array(rows), info["event"]


def bands(rows: np.ndarray) -> dict:
    true, seen, kappa, junction = rows.T[:4]
    err, out = seen - true, {}
    for name, (lo, hi) in CURVES.items():
        m = (junction == 0) & (kappa >= lo) & (kappa < hi)
        if m.sum() < 10:
            continue
        gain = float(np.polyfit(true[m], err[m], 1)[0]) if np.ptp(true[m]) > 0 else float("nan")
        out[name] = {"n": int(m.sum()), "mean_error_m": float(err[m].mean()), "rms_error_m": float(np.sqrt((err[m] ** 2).mean())),
                     "gain": gain, "true_offset_rms_m": float(np.sqrt((true[m] ** 2).mean()))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="stanley")
    ap.add_argument("--reality", default="jetracer-tatami")
    ap.add_argument("--routes", type=int, default=10)
    ap.add_argument("--max-route-s", type=float, default=30.0)
    ap.add_argument("--centerline-weights", default="")
    ap.add_argument("--camera-calibration", default="")
    ap.add_argument("--tail-s", type=float, default=1.0)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    runs = [drive(a.policy, k, a) for k in range(a.routes)]
    tail = int(round(a.tail_s * 30))  # control steps at 30 Hz
    kept = [r[:-tail] if e == "departure" and tail else r for r, e in runs]
    leaving = [r[-tail:] for r, e in runs if e == "departure" and tail]
    rows = np.concatenate(kept)
    res = {"policy": a.policy, "reality": a.reality, "routes": a.routes, "seeds": [EVALUATION_SEED_BASE + k for k in range(a.routes)],
           "departures": sum(e == "departure" for _, e in runs), "tail_s": a.tail_s, "bands": bands(rows),
           "with_the_tails": bands(np.concatenate([r for r, _ in runs]))}
    if leaving:
        lv = np.concatenate(leaving)
        res["leaving"] = {"n": len(lv), "true_offset_mean_m": float(lv[:, 0].mean()),
                          "perceived_offset_mean_m": float(lv[:, 1].mean()),
                          "true_offset_at_start_m": float(np.mean([r[0, 0] for r in leaving]))}
        print(f"leaving (last {a.tail_s:.1f} s of {len(leaving)} departed routes): true offset mean "
              f"{res['leaving']['true_offset_mean_m'] * 100:+.1f} cm (at its start "
              f"{res['leaving']['true_offset_at_start_m'] * 100:+.1f} cm), perceived "
              f"{res['leaving']['perceived_offset_mean_m'] * 100:+.1f} cm")
    for name, b in res["with_the_tails"].items():
        print(f"with the tails: {name:13s} gain {b['gain']:+.2f}")
    for name, b in res["bands"].items():
        print(f"{name:13s} n={b['n']:5d}  offset error mean {b['mean_error_m'] * 100:+.1f} cm, RMS {b['rms_error_m'] * 100:.1f} cm, "
              f"gain {b['gain']:+.2f} (true offset RMS {b['true_offset_rms_m'] * 100:.1f} cm)")
    print(f"departures: {res['departures']} of {a.routes}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
