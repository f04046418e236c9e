"""Lane-tracking metrics of the paper: RMSE, nRMSE = RMSE / W_lane, and sigma of the lateral error."""

from __future__ import annotations

import numpy as np


def lateral_metrics(lateral_error_m: np.ndarray, lane_width_m: float) -> dict[str, float]:
    """``rmse_m``, ``nrmse`` and ``std_m`` of one episode's lateral errors ``e_t``."""
    e = np.asarray(lateral_error_m, float)
    if e.size == 0:
        raise ValueError("no lateral errors to score (empty episode)")
    if not lane_width_m > 0:
        raise ValueError(f"lane width must be positive, got {lane_width_m}")
    rmse = float(np.sqrt(np.mean(e * e)))
    return {"rmse_m": rmse, "nrmse": rmse / lane_width_m, "std_m": float(np.std(e))}
