"""Latency percentiles."""

from __future__ import annotations

import gc

import numpy as np


def quiet_gc() -> None:
    """Move everything allocated at start-up (torch, pybullet, the policy) out of the collector's
    reach and collect young objects less often: a full collection in the loop is a
    millisecond-scale pause in the camera->command path."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(20_000, 50, 1000)


def percentiles(values_ms) -> dict:
    a = np.asarray(list(values_ms), float)
    if not len(a):
        return {"p50": None, "p95": None, "p99": None, "max": None, "n": 0}
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(a.max()), "n": int(len(a))}
