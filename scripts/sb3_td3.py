"""A peer check: Stable-Baselines3's TD3 on our env, scored by our protocol (Table II's 50 routes).

Trains TD3 on ``snowlane/LaneKeeping-v0`` with the state observation, the shipped DDPG's training settings
where they are the env's (all four towns, mu 0.6, heavy snow, 40 000 steps, 2 000 random steps first,
gamma 0.95 as in the paper's Table I) and SB3's defaults for the rest, then runs the 50 evaluation routes
(seeds 900000000-900000049, disjoint from the training episodes' seeds, which are ours:
``seed * 1_000_000 + episode``). SB3 is a dev-only extra (``pip install -e ".[peer]"``), not a dependency.

    python scripts/sb3_td3.py --seeds 0,1,2 --out runs/sb3      # ~5-8 min a seed here, then ~1 min of routes

Writes ``OUT/td3-seed<S>.zip`` (the SB3 model), ``OUT/td3-seed<S>.json`` (its protocol result) and
``OUT/summary.json`` (mean and Student-t interval over the seeds, as ``snowlane eval`` reports over checkpoints).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import snowlane  # noqa: F401  (registers snowlane/LaneKeeping-v0)
from snowlane.eval.protocol import EvalConfig, evaluate_controller, t_interval
from snowlane.seeds import train_seed


class SeededEpisodes(gym.Wrapper):
    """Every reset draws training episode k of the run seed (our seed ranges: never an evaluation route)."""

    def __init__(self, env, run_seed: int):
        super().__init__(env)
        self.run_seed, self.episode = run_seed, 0

    def reset(self, *, seed=None, options=None):
        obs = self.env.reset(seed=train_seed(self.run_seed, self.episode), options=options)
        self.episode += 1
        return obs


class SB3Controller:
    """An SB3 model as a protocol controller (deterministic actions on the state observation)."""

    observation = "state"

    def __init__(self, model):
        self.model = model

    def __call__(self, obs) -> np.ndarray:
        return self.model.predict(np.asarray(obs, np.float32), deterministic=True)[0]


def train_one(seed: int, steps: int, out: Path):
    from stable_baselines3 import TD3
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise

    env = Monitor(SeededEpisodes(gym.make("snowlane/LaneKeeping-v0", observation="state", town="all", friction=0.6,
                                          snow="heavy"), seed))
    noise = NormalActionNoise(np.zeros(2), 0.1 * np.ones(2))  # SB3's documented TD3 example; our DDPG: sigma 0.1
    model = TD3("MlpPolicy", env, gamma=0.95, learning_starts=2000, action_noise=noise, seed=seed, device="cpu",
                verbose=0)
    t0 = time.monotonic()
    model.learn(total_timesteps=steps)
    wall = time.monotonic() - t0
    model.save(out / f"td3-seed{seed}.zip")
    env.close()
    return model, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=40_000)
    ap.add_argument("--routes", type=int, default=50)
    ap.add_argument("--out", default="runs/sb3")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    rows = []
    for seed in (int(s) for s in a.seeds.split(",")):
        model, wall = train_one(seed, a.steps, out)
        res = evaluate_controller(EvalConfig(policy=f"sb3-td3-seed{seed}", routes=a.routes), SB3Controller(model))
        res.pop("per_route", None)
        res["train_wall_s"] = round(wall, 1)
        (out / f"td3-seed{seed}.json").write_text(json.dumps(res, indent=1, default=str))
        rows.append(res)
        print(f"seed {seed}: RMSE {res['rmse_m']:.4f} m, nRMSE {res['nrmse']:.3f}, departures {res['departures']} "
              f"({res['departures_per_km']:.2f}/km), stalls {res['stalls']}, completion {res['completion']:.3f}, "
              f"trained in {wall:.0f} s", flush=True)
    summary = {"seeds": a.seeds, "steps": a.steps, "routes": a.routes}
    for k in ("rmse_m", "nrmse", "departures_per_km", "stalls_per_km", "completion"):
        v = [r[k] for r in rows]
        summary[k] = {"mean": float(np.mean(v)), "ci95_training_seeds": t_interval(v), "per_seed": v}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
