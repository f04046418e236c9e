"""Speed and pose from T265 odometry and the commanded throttle: an extended Kalman filter.

State ``[x, y, yaw, v]`` (world position, heading, forward speed). Prediction: unicycle motion
with the T265's yaw rate as input, and first-order speed dynamics ``dv/dt = (k * throttle - v) / tau``
(k = 3.8 m/s per unit throttle and tau = 0.87 s: the twin car's step response at mu 0.5).
Update: the T265 pose and forward speed, with the measurement noise raised 16x at low tracker
confidence and the sample skipped at confidence 0.

The measurement model is linear (H = I), so the update is filterpy's functional
``filterpy.kalman.update`` (the Joseph-form update of its ``ExtendedKalmanFilter``, without the
class's bookkeeping: 16 us instead of 63 us a sample here, and the car takes 200 samples a second).
The yaw residual is wrapped by moving the measured yaw next to the estimate before the update.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import update as kf_update

from snowlane.real.devices import T265Pose

_H = np.eye(4)


class SpeedPoseEstimator:
    def __init__(self, speed_gain: float = 3.8, speed_tau_s: float = 0.87, pos_sigma_m: float = 0.01,
                 yaw_sigma: float = 0.01, speed_sigma: float = 0.05):
        self.k, self.tau = speed_gain, speed_tau_s
        self.x = np.zeros(4)
        self.P = np.eye(4)
        self.r_base = np.diag([pos_sigma_m ** 2, pos_sigma_m ** 2, yaw_sigma ** 2, speed_sigma ** 2])
        self.initialised = False
        self.t: float | None = None
        self.throttle = 0.0
        self.yaw_rate = 0.0
        self.updates = self.skipped = 0

    def reset(self) -> None:
        self.initialised = False
        self.t = None

    @property
    def speed(self) -> float:
        return float(self.x[3]) if self.initialised else 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        x = self.x
        return float(x[0]), float(x[1]), float(x[2])

    def set_throttle(self, throttle: float) -> None:
        self.throttle = float(throttle)

    def predict_to(self, t: float) -> None:
        if not self.initialised or self.t is None or t <= self.t:
            return
        dt = t - self.t
        self.t = t
        x, y, yaw, v = (float(val) for val in self.x)
        c, s = math.cos(yaw), math.sin(yaw)
        a = math.exp(-dt / self.tau)
        v_new = self.k * self.throttle + (v - self.k * self.throttle) * a
        self.x = np.array([x + v * c * dt, y + v * s * dt, math.remainder(yaw + self.yaw_rate * dt, math.tau), v_new])
        f = np.array([[1, 0, -v * s * dt, c * dt], [0, 1, v * c * dt, s * dt], [0, 0, 1, 0], [0, 0, 0, a]])
        q = np.diag([0.02 * dt, 0.02 * dt, 0.05 * dt, 0.5 * dt])  # process noise grows with dt
        self.P = f @ self.P @ f.T + q

    def update(self, pose: T265Pose) -> None:
        speed = pose.vx * math.cos(pose.yaw) + pose.vy * math.sin(pose.yaw)  # forward component
        z = np.array([pose.x, pose.y, pose.yaw, speed])
        if not np.all(np.isfinite(z)):
            self.skipped += 1
            return
        if not self.initialised:
            self.x = z.copy()
            self.P = self.r_base * 4
            self.initialised, self.t = True, pose.stamp_s
            self.yaw_rate = pose.yaw_rate
            return
        self.predict_to(pose.stamp_s)
        self.yaw_rate = pose.yaw_rate
        if pose.confidence <= 0:
            self.skipped += 1
            return
        r = self.r_base * (1.0 if pose.confidence >= 3 else 16.0)
        z[2] = self.x[2] + math.remainder(z[2] - self.x[2], math.tau)  # the yaw residual, wrapped
        self.x, self.P = kf_update(self.x, self.P, z, r, _H)
        self.x[2] = math.remainder(float(self.x[2]), math.tau)
        self.updates += 1
