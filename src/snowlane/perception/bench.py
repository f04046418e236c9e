"""``snowlane bench perception``: ms per frame of desnowing + centreline DCNN on one core."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

import numpy as np
import torch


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
    from snowlane.perception.centerline import to_tensor
    from snowlane.perception.desnow import flops
    from snowlane.perception.pipeline import PerceptionPipeline
    from snowlane.sim.bench import lane_follower
    from snowlane.sim.env import LaneKeepingEnv

    if cfg.frames < 1 or cfg.threads < 1:
        raise ValueError("frames and threads must be >= 1")
    pipe = PerceptionPipeline(threads=cfg.threads)
    h, w = pipe.input_hw
    env = LaneKeepingEnv(observation="state", town=cfg.town, snow="heavy", width=w, height=h)
    obs, _ = env.reset(seed=0)
    frames = []
    for _ in range(cfg.frames + 5):
        obs, *_ = env.step(lane_follower(obs))
        frames.append(env.camera_image(snowy=True))
    env.close()
    desnow_ms, dcnn_ms, total_ms = [], [], []
    with torch.inference_mode():
        for k, im in enumerate(frames):
            t0 = time.perf_counter()
            x = pipe.desnow(to_tensor(im[None]))
            t1 = time.perf_counter()
            pipe.dcnn(x)
            t2 = time.perf_counter()
            pipe(im)
            t3 = time.perf_counter()
            if k >= 5:  # warm-up frames are not timed
                desnow_ms.append((t1 - t0) * 1e3)
                dcnn_ms.append((t2 - t1) * 1e3)
                total_ms.append((t3 - t2) * 1e3)
    params = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    return {"benchmark": "perception", "input": [h, w], "threads": cfg.threads, "frames": cfg.frames,
            "desnow_ms": _stats(desnow_ms), "dcnn_ms": _stats(dcnn_ms), "pipeline_ms": _stats(total_ms),
            "pipeline_fps": 1e3 / float(np.mean(total_ms)),
            "desnow_params": params(pipe.desnow), "dcnn_params": params(pipe.dcnn),
            "desnow_gflops": flops(pipe.desnow, h) / 1e9, "dcnn_gflops": flops(pipe.dcnn, h) / 1e9,
            "torch": torch.__version__, "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}
