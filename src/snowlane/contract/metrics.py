"""Lane-tracking metrics of the paper: RMSE, nRMSE = RMSE / W_lane, and sigma of the lateral error.

Every report of a lateral error (training curves, the Table II protocol, HIL summaries) uses these."""

from __future__ import annotations

import numpy as np


def rmse(errors) -> float:
    """Root mean square of ``errors`` (NaN for none)."""
    e = np.asarray(errors, float)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def lateral_metrics(lateral_error_m: np.ndarray, lane_width_m: float) -> dict[str, float]:
    """``rmse_m``, ``nrmse`` and ``std_m`` of one episode's lateral errors ``e_t``."""
    e = np.asarray(lateral_error_m, float)
    if e.size == 0:
        raise ValueError("no lateral errors to score (empty episode)")
    if not lane_width_m > 0:
        raise ValueError(f"lane width must be positive, got {lane_width_m}")
    r = rmse(e)
    return {"rmse_m": r, "nrmse": r / lane_width_m, "std_m": float(np.std(e))}
