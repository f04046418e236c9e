"""``snowlane bench env`` (env step rates and renderer costs, measured in one run) and ``snowlane bench
perception`` (ms per frame of desnowing + centreline DCNN on one core, on the twin's snowy frames)."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

import numpy as np
import torch

from snowlane.contract.camera import CameraConfig
from snowlane.perception.desnow import flops
from snowlane.perception.pipeline import ENGINES, PerceptionPipeline
from snowlane.sim.camera import FastRenderer, PyBulletRenderer
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.texture import town_texture
from snowlane.sim.town import load_town
from snowlane.sim.world import PhysicsConfig, World


@dataclass(frozen=True)
class EnvBenchConfig:
    """Arguments of ``snowlane bench env``."""

    seconds: float = 4.0
    """Wall time spent stepping each env mode (s)."""
    renders: int = 60
    """Frames rendered per renderer and resolution (the renderer comparison)."""
    frames: int = 400
    """Camera frames timed for the plain twin and for the profile (the ``*_frame_ms`` figures)."""
    town: str = "maple"
    """Town used for stepping and rendering."""
    reality: str = "jetracer-tatami"
    """Reality profile of the ``reality_*`` figures."""


BENCH_SPEED_MPS = 1.2
"""The speed the benchmark's driver holds: PyBullet's step costs more on a slow car (about 1.4x at 0.6 m/s
than at 1.2 m/s here), so the plain twin and a profile (a slower car) are compared at one operating point."""


def lane_follower(obs, trim: float = 0.0) -> np.ndarray:
    """A lane-following P controller on the state vector that holds about :data:`BENCH_SPEED_MPS` (a few
    microseconds per call); ``trim`` is added to its throttle (see :class:`_Stepper`)."""
    if isinstance(obs, dict):
        v, d, phi = obs["kinematics"]
        c0, c1 = -d, -np.tan(phi)
    else:
        v, c0, c1 = obs[2], obs[3], obs[4]
    throttle = min(max(0.3 + trim + 0.5 * (BENCH_SPEED_MPS - float(v)), 0.0), 1.0)
    return np.array([-(2.5 * c0 + 1.2 * c1), throttle], np.float32)


def _speed(obs) -> float:
    return float(obs["kinematics"][0] if isinstance(obs, dict) else obs[2])


class _Stepper:
    """Steps one env with :func:`lane_follower`, resetting it (on seeds of its step count) when an episode ends."""

    def __init__(self, env: LaneKeepingEnv):
        self.env, self.steps, self.resets, self.seconds = env, 0, 0, 0.0
        self.obs, _ = env.reset(seed=0)
        self.trim = 0.0
        """Integral of the speed error: a slower car (a profile's weaker motor, dead band, battery sag) gets
        the throttle that holds the same speed, since PyBullet's step cost depends on the speed."""

    def step(self) -> bool:
        """One step; whether it ended an episode (and reset the env)."""
        self.trim = min(max(self.trim + 0.01 * (BENCH_SPEED_MPS - _speed(self.obs)), -0.3), 0.5)
        self.obs, _, term, trunc, _ = self.env.step(lane_follower(self.obs, self.trim))
        self.steps += 1
        if term or trunc:
            self.resets += 1
            self.obs, _ = self.env.reset(seed=self.steps)
        return bool(term or trunc)

    def run(self, n: int) -> None:
        """``n`` steps, their wall time added to :attr:`seconds`."""
        t0 = time.perf_counter()
        for _ in range(n):
            self.step()
        self.seconds += time.perf_counter() - t0

    def result(self) -> dict:
        return {"steps_per_s": self.steps / self.seconds, "steps": self.steps, "resets": self.resets}


def _steps_per_s(envs: list[LaneKeepingEnv], seconds: float) -> list[dict]:
    """Step rates of several envs measured in interleaved slices of 100 steps (each gets ``seconds`` of wall
    time in all), so a machine that slows down or speeds up during the run weighs on every env alike."""
    steppers = [_Stepper(e) for e in envs]
    while min(s.seconds for s in steppers) < seconds:
        for s in steppers:
            s.run(100)
    return [s.result() for s in steppers]

def _render_ms(renderer, poses) -> float:
    renderer.render(*poses[0])
    t0 = time.perf_counter()
    for p in poses:
        renderer.render(*p)
    return (time.perf_counter() - t0) / len(poses) * 1e3


def _frame_ms(envs: list[LaneKeepingEnv], frames: int) -> list[float]:
    """ms per delivered camera frame (render, snow and, under a profile, the lens) of each env, the car
    driving; the envs take turns frame by frame, and the first frame of an episode (which builds its snowy
    texture) is not timed."""
    steppers = [_Stepper(e) for e in envs]
    totals, timed = [0.0] * len(envs), [0] * len(envs)
    while min(timed) < frames:
        for i, s in enumerate(steppers):
            if s.step():
                s.env.camera_image(snowy=True)  # the new episode's texture, untimed
            s.env._frames = {}  # time the frame itself, not the cache
            t0 = time.perf_counter()
            s.env.camera_image(snowy=True)
            totals[i] += time.perf_counter() - t0
            timed[i] += 1
    return [t / n * 1e3 for t, n in zip(totals, timed)]


def _env(observation: str, cfg: EnvBenchConfig, size: int, reality: str = "") -> LaneKeepingEnv:
    return LaneKeepingEnv(observation=observation, town=cfg.town, snow="heavy", width=size, height=size,
                          reality=reality)


def bench_env(cfg: EnvBenchConfig) -> dict:
    """Run the benchmark and return the JSON-ready result."""
    if cfg.seconds <= 0 or cfg.renders < 1 or cfg.frames < 1:
        raise ValueError("seconds must be positive, renders and frames >= 1")
    results = []
    for observation in ("state", "image"):  # the plain twin and the profile, interleaved
        envs = [_env(observation, cfg, 84), _env(observation, cfg, 84, cfg.reality)]
        results += _steps_per_s(envs, cfg.seconds)
        for e in envs:
            e.close()
    state, reality_state, image, reality_image = results
    envs = [_env("state", cfg, 224), _env("state", cfg, 224, cfg.reality)]
    frame_ms = dict(zip(("plain", "reality"), _frame_ms(envs, cfg.frames)))
    for e in envs:
        e.close()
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
        "reality": cfg.reality,
        "reality_state_steps_per_s": round(reality_state["steps_per_s"], 1),
        "reality_image_steps_per_s": round(reality_image["steps_per_s"], 1),
        "plain_frame_ms": round(frame_ms["plain"], 4),
        "reality_frame_ms": round(frame_ms["reality"], 4),
        "reality_frame_ratio": round(frame_ms["reality"] / frame_ms["plain"], 3),
        "reality_state_step_ratio": round(reality_state["steps_per_s"] / state["steps_per_s"], 3),
        "fast_renderer_ms": fast,
        "pybullet_renderer_ms": ref,
        "speedup": {k: round(ref[k] / fast[k], 1) for k in fast},
        "details": {
            "state": state, "image": image, "image_size": "84x84", "snow": "heavy", "town": cfg.town,
            "physics_dt_s": PhysicsConfig().physics_dt_s, "control_dt_s": PhysicsConfig().control_dt_s,
            "renders_per_size": cfg.renders, "frames": cfg.frames, "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "threads": "one process, one thread",
        },
    }


# ---------------------------------------------------------------------------- perception on twin frames
@dataclass(frozen=True)
class PerceptionBenchConfig:
    """Arguments of ``snowlane bench perception``."""

    frames: int = 60
    """Timed frames (real camera frames from the twin, heavy snow)."""
    threads: int = 1
    """Torch threads (the issue's measure: one core)."""
    town: str = "alder"
    """Town the frames come from."""


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def bench_perception(cfg: PerceptionBenchConfig) -> dict:
    """Per-stage ms of the car's perception pipeline for each engine (torch, ONNX Runtime), with and without
    desnowing, on the same frames; the top-level figures are the car's default (ONNX Runtime, desnowing on)."""
    if cfg.frames < 1 or cfg.threads < 1:
        raise ValueError("frames and threads must be >= 1")
    ref = PerceptionPipeline(threads=cfg.threads)
    h, w = ref.input_hw
    env = LaneKeepingEnv(observation="state", town=cfg.town, snow="heavy", width=224, height=224)
    obs, _ = env.reset(seed=0)
    frames = []
    for _ in range(cfg.frames + 5):
        obs, *_ = env.step(lane_follower(obs))
        frames.append(env.camera_image(snowy=True))  # the car's 224 x 224 frame, resized by the pipeline
    env.close()
    runs = {}
    for engine in ENGINES:
        for desnow in (True, False):
            pipe = ref if engine == "torch" and desnow else PerceptionPipeline(threads=cfg.threads, engine=engine,
                                                                                desnow=desnow)
            stages = {"prepare": [], "desnow": [], "dcnn": [], "total": []}
            for k, im in enumerate(frames):
                t = time.perf_counter()
                pipe(im)
                total = (time.perf_counter() - t) * 1e3
                if k >= 5:  # warm-up frames are not timed
                    for name, ms in pipe.last_ms.items():
                        stages[name].append(ms)
                    stages["total"].append(total)
            runs[f"{engine}{'' if desnow else '_no_desnow'}"] = {k: _stats(v) for k, v in stages.items()}
    params = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    best = runs["onnx"]
    return {"benchmark": "perception", "camera": [224, 224], "input": [h, w], "threads": cfg.threads,
            "frames": cfg.frames, "engine": "onnx", "desnow_ms": best["desnow"], "dcnn_ms": best["dcnn"],
            "pipeline_ms": best["total"], "pipeline_fps": 1e3 / best["total"]["mean"], "runs": runs,
            "desnow_params": params(ref.desnow), "dcnn_params": params(ref.dcnn),
            "desnow_gflops": flops(ref.desnow, h) / 1e9, "dcnn_gflops": flops(ref.dcnn, h) / 1e9,
            "torch": torch.__version__, "onnxruntime": _ort_version(),
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__
