"""``snowlane bench hil``: camera->command latency over the Zenoh link, without and with the policy."""

from __future__ import annotations

import os
import platform
import resource
import time
from dataclasses import dataclass

import numpy as np

from snowlane.hil import codec
from snowlane.hil.car import CarNodeConfig
from snowlane.hil.session import SessionConfig, run_session
from snowlane.hil.twin import TwinConfig
from snowlane.hil.twin_node import TwinNodeConfig


@dataclass(frozen=True)
class HilBenchConfig:
    """Arguments of ``snowlane bench hil``."""

    seconds: float = 60.0
    """Seconds of each run (real-time clock, 30 Hz frames)."""
    camera_size: int = 224
    """Frame side (px)."""
    policy: str = "ar-cadpg"
    """Policy of the second run (the first runs none: the link alone)."""
    engine: str = "onnx"
    """The car's inference engine in the second run ('onnx' or 'torch')."""
    desnow: bool = True
    """Desnow frames in the second run."""
    town: str = "alder"
    rt_priority: int = 10
    """SCHED_FIFO priority of the link's threads in both nodes (0: normal scheduling, to compare)."""


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cfg: HilBenchConfig, policy: str) -> tuple[dict, float, float]:
    twin = TwinConfig(town=cfg.town, duration_s=cfg.seconds, camera_size=cfg.camera_size)
    c0, t0 = _cpu_s(), time.monotonic()
    res = run_session(twin, TwinNodeConfig(clock="realtime", progress=False, rt_priority=cfg.rt_priority),
                      CarNodeConfig(policy=policy, rt_priority=cfg.rt_priority, engine=cfg.engine, desnow=cfg.desnow),
                      SessionConfig(), quiet=True)
    return res, _cpu_s() - c0, time.monotonic() - t0


def map_decode_ms(repeats: int = 20) -> dict:
    """Decode time of the largest map the car accepts (``codec.MAX_MAP_POINTS`` poses), against the frame period."""
    xy = np.cumsum(np.random.default_rng(0).normal(size=(codec.MAX_MAP_POINTS, 2)) * 0.02, axis=0)
    payload, drops = codec.encode_map(xy, np.zeros(len(xy)), 0.0), codec.DropCounter()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        codec.decode_map(payload, drops)
        times.append((time.perf_counter() - t) * 1e3)
    return {"points": codec.MAX_MAP_POINTS, "bytes": len(payload), "p50": float(np.median(times)), "max": max(times),
            "frame_period_ms": 1000 / 30}


def bench_hil(cfg: HilBenchConfig) -> dict:
    if not cfg.seconds > 0:
        raise ValueError(f"seconds must be positive, got {cfg.seconds}")
    largest_map = map_decode_ms()
    bare, cpu_bare, wall_bare = _run(cfg, "none")
    full, cpu_full, wall_full = _run(cfg, cfg.policy)
    pick = lambda lat: {k: lat[k] for k in ("p50", "p95", "p99", "max", "n")}  # noqa: E731
    drops = sum(bare["drops"].values())
    return {"benchmark": "hil", "seconds": cfg.seconds, "frame": [cfg.camera_size, cfg.camera_size, 3],
            "clock": "realtime", "rt_priority": cfg.rt_priority, "latency_ms": pick(bare["latency_ms"]), "transport_ms": pick(bare["transport_ms"]),
            "latency_with_policy_ms": pick(full["latency_ms"]), "policy": cfg.policy,
            "policy_compute_ms": full["compute_ms"], "engine": (full["car"] or {}).get("engine"),
            "stage_ms": (full["car"] or {}).get("stage_ms"),
            "frames_answered_with_policy": full["twin"]["commands"], "frames_sent_with_policy": full["twin"]["frames"],
            "drops": drops, "drops_with_policy": sum(full["drops"].values()), "desnow": cfg.desnow,
            "frames": bare["twin"]["frames"], "unanswered_frames": bare["twin"]["frames"] - bare["twin"]["commands"],
            "unanswered_frames_with_policy": full["twin"]["frames"] - full["twin"]["commands"],
            "scheduling": bare["scheduling"], "largest_map_decode_ms": largest_map,
            "cpu_percent": 100.0 * cpu_bare / wall_bare, "cpu_percent_with_policy": 100.0 * cpu_full / wall_full,
            "note": "cpu_percent: both processes (twin incl. physics and rendering, car), % of one core, "
                    "including start-up", "cores": os.cpu_count(), "cpu": platform.processor() or platform.machine()}
