"""Lane geometry the twin and the car compute alike: the vehicle-frame centreline cubic and the
junction window.

The twin fits the cubic to its route (``sim/route.py``, the labels and the 'state' observation);
the car fits it to its track map (``real/trackmap.py``, inside junctions). Both call
:func:`centerline_cubic`, so the car's map inputs are the twin's truth inputs at the same pose.
"""

from __future__ import annotations

import math

import numpy as np

_POWERS = np.arange(4)

LOOKAHEAD_M = 1.5
"""Span of the centreline fit ahead of the car (m)."""
FIT_SAMPLES = 16
"""Centreline points per fit."""
JUNCTION_BEHIND_M, JUNCTION_AHEAD_M = 0.3, 0.8
"""The stretch of route around the car (m behind, m ahead) that counts as 'in a junction': there
the camera cannot see which way the route turns, and the map steers instead."""


def to_vehicle_frame(px: np.ndarray, py: np.ndarray, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World points -> the vehicle frame of pose ``(x, y, yaw)`` (x forward, y left)."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = px - x, py - y
    return dx * c + dy * s, dy * c - dx * s


def centerline_cubic(px: np.ndarray, py: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Least-squares ``[c0, c1, c2, c3]`` of ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3`` through the world
    points ``(px, py)`` seen from pose ``(x, y, yaw)``."""
    vx, vy = to_vehicle_frame(px, py, x, y, yaw)
    a = vx[:, None] ** _POWERS
    try:
        return np.linalg.solve(a.T @ a, a.T @ vy)
    except np.linalg.LinAlgError:  # degenerate view (e.g. the car across the lane)
        return np.linalg.lstsq(a, vy, rcond=None)[0]


def lookahead_offsets(step_m: float, lookahead_m: float = LOOKAHEAD_M, samples: int = FIT_SAMPLES) -> np.ndarray:
    """Index offsets of the fit's points along a path sampled every ``step_m``."""
    return np.rint(np.linspace(0.0, lookahead_m, samples) / step_m).astype(np.intp)
