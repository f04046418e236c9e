"""How the car's perception follows the car's offset and heading, open loop: the car placed at a grid of lateral
offsets and heading errors at points along the evaluation's routes of a reality (the truth read here, for scoring
only), and the perceived offset and heading regressed on the true ones.

Usage: python scripts/perception_sweep.py [--reality jetracer-tatami] [--routes 10] [--every-m 1.5]
       [--centerline-weights W.pt] [--camera-calibration CAL] [--snow light] [--hidden-markers N] [--labeller]
       [--out sweep.json]

Why open loop: in a closed-loop drive the controller steers on what perception says, so the car's true offset is
largely *made by* the perception's error (the car follows a biased reading off the centre), and the slope of the
error against the true offset is pulled towards -1 whatever the perception sees (``closed_loop_perception.py``'s
gain: -0.9 on tatami's straights, against an open-loop slope of 0.4-0.6 for the same weights). Here the poses are
set, not steered into, so the slopes say what the network reads: ``d_gain`` 1 for a perception that follows the
offset, 0 for one blind to it; ``d_from_phi`` how much a heading error leaks into the offset it reads.
"""

import argparse
import json
import math

import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.eval.protocol import EVALUATION_SEED_BASE, EvalConfig
from snowlane.perception.centerline import pose_from_coefficients
from snowlane.perception.labeller import ClothoidLabeller
from snowlane.sim.env import LaneKeepingEnv

OFFSETS_M = np.linspace(-0.08, 0.08, 5)
HEADINGS_RAD = np.linspace(-0.1, 0.1, 3)
BANDS = {"right curves": (-np.inf, -0.3), "straight-ish": (-0.3, 0.3), "left curves": (0.3, np.inf)}
"""Route curvature at the point (1/m; < 0 bending right)."""


def sweep_route(route: int, a) -> list[tuple]:
    """(true d, true phi, perceived d, perceived phi, curvature, labeller d, labeller phi) for every pose of the grid
    at every point (the labeller's NaN where it refuses the frame, or without ``--labeller``)."""
    cfg = EvalConfig()
    towns = [t.strip() for t in cfg.towns.split(",")]
    env = LaneKeepingEnv(observation="perceived", town=towns[route % len(towns)], friction=cfg.friction,
                         snow=a.snow or cfg.snow, hidden_markers=cfg.hidden_markers if a.hidden_markers < 0 else a.hidden_markers,
                         reality=a.reality, camera_calibration=a.camera_calibration,
                         centerline_weights=a.centerline_weights, desnow=False)
    env.reset(seed=EVALUATION_SEED_BASE + route)
    rows, labeller = [], None
    for s in np.arange(a.every_m, min(env.route.length - 1.5, a.max_m), a.every_m):
        x0, y0, yaw0 = env.route.path.at(float(s))
        env.place(x0, y0, yaw0)
        if env._in_junction():  # the car steers on the map there: not perception's job
            continue
        kappa = env._info(None, {})["curvature"]
        for off in OFFSETS_M:
            for dyaw in HEADINGS_RAD:
                env.place(x0 - off * math.sin(yaw0), y0 + off * math.cos(yaw0), yaw0 + dyaw)
                env.steps += 1  # a new frame: fresh snowfall and camera noise
                info = env._info(None, {})
                p = env.pipeline(env.camera_image(snowy=True))
                ld = lphi = math.nan
                if a.labeller:  # what fine-tune perception's labels say of the same frame, as the DCNN sees it
                    img = p.rectified if p.rectified is not None else env.camera_image(snowy=True)
                    labeller = labeller or ClothoidLabeller(CameraConfig(width=img.shape[1], height=img.shape[0]))
                    lab = labeller.label(img)
                    if lab.ok:
                        ld, lphi = pose_from_coefficients(lab.coefficients)
                rows.append((info["lateral_error_m"], info["heading_error_rad"], p.lateral_m, p.heading_rad, kappa, ld, lphi))
    env.close()
    return rows


def fit(rows: np.ndarray) -> dict:
    rows = rows[np.isfinite(rows[:, 2])]
    d, phi, pd, pphi = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]
    a = np.c_[d, phi, np.ones(len(d))]
    cd, *_ = np.linalg.lstsq(a, pd, rcond=None)
    cp, *_ = np.linalg.lstsq(a, pphi, rcond=None)
    resid = pd - a @ cd
    return {"n": int(len(d)), "d_gain": float(cd[0]), "d_from_phi_m_per_rad": float(cd[1]), "d_bias_m": float(cd[2]),
            "d_residual_rms_m": float(np.sqrt(np.mean(resid ** 2))), "d_error_rms_m": float(np.sqrt(np.mean((pd - d) ** 2))),
            "phi_gain": float(cp[1]), "phi_from_d_rad_per_m": float(cp[0])}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reality", default="jetracer-tatami")
    ap.add_argument("--routes", type=int, default=10)
    ap.add_argument("--every-m", type=float, default=1.5)
    ap.add_argument("--max-m", type=float, default=30.0, help="sweep each route's first this many metres")
    ap.add_argument("--centerline-weights", default="")
    ap.add_argument("--camera-calibration", default="")
    ap.add_argument("--snow", default="", help="snow level (default: the evaluation's, heavy)")
    ap.add_argument("--hidden-markers", type=int, default=-1, help="hidden markers per route (default: the evaluation's)")
    ap.add_argument("--labeller", action="store_true",
                    help="also fit the clothoid labeller's reading of each frame (fine-tune perception's labels)")
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    rows = np.array([r for k in range(a.routes) for r in sweep_route(k, a)])
    res = {"reality": a.reality, "routes": a.routes, "snow": a.snow or EvalConfig().snow,
           "seeds": [EVALUATION_SEED_BASE + k for k in range(a.routes)],
           "weights": a.centerline_weights or "shipped", "offsets_m": OFFSETS_M.tolist(), "headings_rad": HEADINGS_RAD.tolist(),
           "all": fit(rows), "bands": {}}
    for name, (lo, hi) in BANDS.items():
        m = (rows[:, 4] >= lo) & (rows[:, 4] < hi)
        if m.sum() >= 3 * len(OFFSETS_M) * len(HEADINGS_RAD):
            res["bands"][name] = fit(rows[m])
    if a.labeller:
        res["labeller"] = fit(rows[:, [0, 1, 5, 6]])
        res["labeller"]["accepted"] = float(np.isfinite(rows[:, 5]).mean())
    for name, b in [("all", res["all"]), *res["bands"].items(), *(("labeller", res["labeller"]),) * a.labeller]:
        print(f"{name:13s} n={b['n']:5d}  perceived d = {b['d_gain']:.2f} d {b['d_from_phi_m_per_rad']:+.3f} phi "
              f"{b['d_bias_m'] * 100:+.1f} cm (residual {b['d_residual_rms_m'] * 100:.1f} cm; error RMS "
              f"{b['d_error_rms_m'] * 100:.1f} cm)   perceived phi = {b['phi_gain']:.2f} phi")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
