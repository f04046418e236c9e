"""Does the desnowing net earn its cost? The centreline DCNN's lateral-offset error at 0 / 0.5 / 1 m ahead with
and without desnowing, on camera frames of the twin and of a reality profile (the truth scores, nothing else).

    python scripts/desnow_worth.py --profiles twin,jetracer-tatami --frames 300 --out runs/desnow_worth.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from snowlane.perception.centerline import OFFSETS_M, lateral_offsets
from snowlane.perception.pipeline import PerceptionPipeline
from snowlane.sim.bench import lane_follower
from snowlane.sim.env import LaneKeepingEnv


def frames(profile: str, n: int, snow: str, town: str, seed: int):
    env = LaneKeepingEnv(observation="state", town=town, snow=snow, width=224, height=224,
                         reality="" if profile == "twin" else profile)
    obs, _ = env.reset(seed=seed)
    out = []
    for k in range(n * 3):
        obs, _, term, trunc, _ = env.step(lane_follower(obs))  # the truth drives; every third frame is kept
        if term or trunc:
            obs, _ = env.reset(seed=seed + k + 1)
        if k % 3 == 0:
            out.append((env.camera_image(snowy=True), env.coefficients()))
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", default="twin,jetracer-tatami")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--snow", default="heavy")
    ap.add_argument("--town", default="alder")
    ap.add_argument("--seed", type=int, default=910_000_000)
    ap.add_argument("--out", default="runs/desnow_worth.json")
    a = ap.parse_args()
    pipes = {"desnow": PerceptionPipeline(engine="onnx"), "no_desnow": PerceptionPipeline(engine="onnx", desnow=False)}
    res = {}
    for profile in a.profiles.split(","):
        data = frames(profile, a.frames, a.snow, a.town, a.seed)
        res[profile] = {}
        for name, pipe in pipes.items():
            err = np.array([lateral_offsets(pipe(im).coefficients) - lateral_offsets(c) for im, c in data])
            rmse = np.sqrt((err ** 2).mean(axis=0)) * 100
            res[profile][name] = {f"rmse_cm_at_{x:g}m": float(r) for x, r in zip(OFFSETS_M, rmse)}
            print(profile, name, " ".join(f"{x:g} m: {r:.2f} cm" for x, r in zip(OFFSETS_M, rmse)), flush=True)
    with open(a.out, "w") as f:
        json.dump({"args": vars(a), "results": res}, f, indent=1)


if __name__ == "__main__":
    main()
