"""Classical lane-keeping baselines that read the same centreline cubic as AR-RDPG.

Both controllers take the state observation ``[d, phi, v, c0, c1, c2, c3]`` and
return the JetRacer action ``[steering, throttle]`` (steering +1 = full right).
The cubic ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3`` is the lane centreline in the car
frame (x forward, y left, origin mid-axles).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SpeedPolicy:
    """Throttle from a target speed that drops in curves (shared by both baselines)."""

    cruise_mps: float = 1.0
    """Target speed on straights (m/s)."""
    lateral_accel_mps2: float = 1.2
    """Curve speed limit sqrt(a / |kappa|) (m/s^2); keep it under mu * g."""
    gain: float = 0.8
    """Throttle per m/s of speed error."""
    max_speed_mps: float = 4.0
    """Motor free speed at full throttle (feed-forward scale)."""

    def throttle(self, v: float, c: np.ndarray, preview_m: float = 0.8) -> float:
        xs = np.linspace(0.0, preview_m, 5)
        kappa = np.abs(2 * c[2] + 6 * c[3] * xs).max()  # curvature of the cubic ahead (small-slope)
        target = min(self.cruise_mps, math.sqrt(self.lateral_accel_mps2 / max(kappa, 1e-6)))
        return float(np.clip(target / self.max_speed_mps + self.gain * (target - v), -1.0, 1.0))


@dataclass(frozen=True)
class Stanley:
    """Stanley: delta = psi_e + atan(k * e_fa / (k_s + v)), e_fa at the front axle.

    Gains tuned once on the training towns at friction 0.6 (see README).
    """

    observation = "state"  # class attribute, not a field: what the controller reads (as a Policy says)

    k: float = 2.0
    """Cross-track gain (1/s)."""
    k_soft: float = 0.3
    """Softening speed (m/s)."""
    wheelbase_m: float = 0.26
    max_steer_rad: float = 0.44
    speed: SpeedPolicy = SpeedPolicy()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        v, c = float(obs[2]), np.asarray(obs[3:7], float)
        xf = self.wheelbase_m / 2
        e_fa = c[0] + c[1] * xf + c[2] * xf ** 2 + c[3] * xf ** 3  # centreline left of the front axle
        psi_e = math.atan(c[1] + 2 * c[2] * xf + 3 * c[3] * xf ** 2)
        delta = psi_e + math.atan2(self.k * e_fa, self.k_soft + abs(v))  # + steers left
        steering = -delta / self.max_steer_rad  # JetRacer: +1 is full right
        return np.array([np.clip(steering, -1, 1), self.speed.throttle(v, c)], np.float32)


@dataclass(frozen=True)
class PurePursuit:
    """Pure pursuit: delta = atan(2 L sin(alpha) / L_d), look-ahead L_d = k v + L_0."""

    observation = "state"

    k: float = 0.3
    """Look-ahead growth with speed (s)."""
    lookahead_min_m: float = 0.45
    """L_0 (m)."""
    wheelbase_m: float = 0.26
    max_steer_rad: float = 0.44
    speed: SpeedPolicy = SpeedPolicy()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        v, c = float(obs[2]), np.asarray(obs[3:7], float)
        ld = self.k * abs(v) + self.lookahead_min_m
        # goal point: where the cubic is ld from the rear axle (x measured from mid-axles)
        xr = -self.wheelbase_m / 2
        xs = np.linspace(0.05, ld + 0.2, 40)
        ys = c[0] + c[1] * xs + c[2] * xs ** 2 + c[3] * xs ** 3
        dist = np.hypot(xs - xr, ys)
        i = int(np.argmin(np.abs(dist - ld)))
        alpha = math.atan2(ys[i], xs[i] - xr)
        delta = math.atan2(2 * self.wheelbase_m * math.sin(alpha), dist[i])
        steering = -delta / self.max_steer_rad
        return np.array([np.clip(steering, -1, 1), self.speed.throttle(v, c)], np.float32)


CONTROLLERS = {"stanley": Stanley, "pure-pursuit": PurePursuit}
