"""``snowlane bench env``: env step rates and renderer costs, measured in one run."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

import numpy as np

from snowlane.sim.camera import CameraConfig, FastRenderer, PyBulletRenderer
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.texture import town_texture
from snowlane.sim.town import load_town
from snowlane.sim.world import World


@dataclass(frozen=True)
class EnvBenchConfig:
    """Arguments of ``snowlane bench env``."""

    seconds: float = 4.0
    """Wall time spent stepping each env mode (s)."""
    renders: int = 60
    """Frames rendered per renderer and resolution."""
    town: str = "maple"
    """Town used for stepping and rendering."""


def lane_follower(obs) -> np.ndarray:
    """A lane-following P controller on the state vector (a few microseconds per call)."""
    if isinstance(obs, dict):
        _, d, phi = obs["kinematics"]
        c0, c1 = -d, -np.tan(phi)
    else:
        c0, c1 = obs[3], obs[4]
    return np.array([-(2.5 * c0 + 1.2 * c1), 0.3], np.float32)


def _steps_per_s(env: LaneKeepingEnv, seconds: float) -> dict:
    obs, _ = env.reset(seed=0)
    steps = resets = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            obs, _, term, trunc, _ = env.step(lane_follower(obs))
            steps += 1
            if term or trunc:
                resets += 1
                obs, _ = env.reset(seed=steps)
    dt = time.perf_counter() - t0
    return {"steps_per_s": steps / dt, "steps": steps, "resets": resets}


def _render_ms(renderer, poses) -> float:
    renderer.render(*poses[0])
    t0 = time.perf_counter()
    for p in poses:
        renderer.render(*p)
    return (time.perf_counter() - t0) / len(poses) * 1e3


def bench_env(cfg: EnvBenchConfig) -> dict:
    """Run the benchmark and return the JSON-ready result."""
    state_env = LaneKeepingEnv(observation="state", town=cfg.town, snow="heavy")
    state = _steps_per_s(state_env, cfg.seconds)
    state_env.close()
    image_env = LaneKeepingEnv(observation="image", town=cfg.town, snow="heavy", width=84, height=84)
    image = _steps_per_s(image_env, cfg.seconds)
    image_env.close()
    town = load_town(cfg.town)
    tex, frame = town_texture(cfg.town)
    lane = max(town.lanes, key=lambda l: l.path.length)
    poses = [lane.path.at(s) for s in np.linspace(0.0, lane.path.length, cfg.renders)]
    fast, ref = {}, {}
    with World() as world:
        for w in (84, 224):
            cam = CameraConfig(width=w, height=w)
            fast[f"{w}x{w}"] = round(_render_ms(FastRenderer(cam, tex, frame), poses), 4)
            ref[f"{w}x{w}"] = round(_render_ms(PyBulletRenderer(cam, tex, frame, world.client), poses), 4)
    return {
        "state_steps_per_s": round(state["steps_per_s"], 1),
        "image_steps_per_s": round(image["steps_per_s"], 1),
        "fast_renderer_ms": fast,
        "pybullet_renderer_ms": ref,
        "speedup": {k: round(ref[k] / fast[k], 1) for k in fast},
        "details": {
            "state": state, "image": image, "image_size": "84x84", "snow": "heavy", "town": cfg.town,
            "physics_dt_s": state_env.config.physics.physics_dt_s,
            "control_dt_s": state_env.config.physics.control_dt_s,
            "renders_per_size": cfg.renders, "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "threads": "one process, one thread",
        },
    }
