"""Speed and pose from T265 odometry and the commanded throttle: an extended Kalman filter.

State ``[x, y, yaw, v]`` (world position, heading, forward speed). Prediction: unicycle motion
with the T265's yaw rate as input, and first-order speed dynamics ``dv/dt = (k * throttle - v) / tau``
(k = 3.8 m/s per unit throttle and tau = 0.87 s: the twin car's step response at mu 0.5).

Between T265 samples the yaw rate is the last measured one plus what the steering commanded since
changed it: the commands, delayed by the actuators' dead time and lagged like the servo, turn a
kinematic bicycle (``yaw rate = -v tan(max_steer * steering) / wheelbase``), and only the model's
*change* since the sample is added, so a trim or lock the car does not share with the nominal model
cancels. A T265 gap (0.1-0.3 s, docs/twin.md) on a sharp S-bend otherwise holds the yaw rate of the
first corner through the second: 0.27 rad of heading lost in 0.25 s, and a departure.
Update: the T265 pose and forward speed, with the measurement noise raised 16x at low tracker
confidence and the sample skipped at confidence 0.

The measurement model is linear (H = I), so the update is filterpy's functional
``filterpy.kalman.update`` (the Joseph-form update of its ``ExtendedKalmanFilter``, without the
class's bookkeeping: 16 us instead of 63 us a sample here, and the car takes 200 samples a second).
The yaw residual is wrapped by moving the measured yaw next to the estimate before the update.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from filterpy.kalman import update as kf_update

from snowlane.real.devices import T265Pose

_H = np.eye(4)
MAX_STEP_S = 0.01
"""The longest prediction step: the T265's 200 Hz samples are one step each, a gap of 0.25 s is 25."""
MAX_GAP_S = 2.0
"""The longest stretch the filter integrates open loop. A sample later than that after the last one fused
starts the filter afresh from it (``restarts``): dead reckoning over seconds is no estimate, and a stamp far
ahead (a device glitch, a corrupted message) must not cost a step per 10 ms up to it. A pose asked for
further ahead (:meth:`SpeedPoseEstimator.at`) is the one ``MAX_GAP_S`` ahead."""


class SpeedPoseEstimator:
    def __init__(self, speed_gain: float = 3.8, speed_tau_s: float = 0.87, pos_sigma_m: float = 0.01,
                 yaw_sigma: float = 0.01, speed_sigma: float = 0.05, wheelbase_m: float = 0.26,
                 max_steer_rad: float = 0.44, steer_delay_s: float = 0.08, servo_tau_s: float = 0.05):
        self.k, self.tau = speed_gain, speed_tau_s
        self.wheelbase, self.max_steer = wheelbase_m, max_steer_rad
        """The nominal JetRacer's (the twin's car): the yaw-rate model between T265 samples."""
        self.steer_delay, self.servo_tau = steer_delay_s, servo_tau_s
        """A command turns the wheels this long after its stamp (the stock servo's dead time), through a lag."""
        self.commands: deque[tuple[float, float]] = deque(maxlen=64)  # (stamp, steering), newest last
        self.wheel = 0.0  # the steering the wheels are modelled to have now
        self.rate_ref = 0.0  # the model's yaw rate at the last T265 sample
        self.x = np.zeros(4)
        self.P = np.eye(4)
        self.r_base = np.diag([pos_sigma_m ** 2, pos_sigma_m ** 2, yaw_sigma ** 2, speed_sigma ** 2])
        self.initialised = False
        self.t: float | None = None
        self.throttle = 0.0
        self.yaw_rate = 0.0
        self.updates = self.skipped = self.late = self.restarts = 0

    def reset(self) -> None:
        self.initialised = False
        self.t = None
        self.commands.clear()
        self.wheel = self.rate_ref = 0.0

    @property
    def speed(self) -> float:
        return float(self.x[3]) if self.initialised else 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        x = self.x
        return float(x[0]), float(x[1]), float(x[2])

    def set_throttle(self, throttle: float) -> None:
        self.throttle = float(throttle)

    def set_steering(self, steering: float, stamp_s: float) -> None:
        """The steering command sent for the frame stamped ``stamp_s`` (agent units, [-1, 1])."""
        self.commands.append((float(stamp_s), float(steering)))

    def _commanded(self, t: float) -> float:
        """The steering command in force at the wheels' input at ``t`` (the newest sent before t - delay)."""
        due = t - self.steer_delay
        for stamp, steering in reversed(self.commands):
            if stamp <= due:
                return steering
        return self.wheel  # nothing sent that long ago yet: the wheels stay as they are

    def _turn(self, wheel: float, v: float) -> float:
        return -v * math.tan(self.max_steer * max(-1.0, min(1.0, wheel))) / self.wheelbase

    def at(self, t: float) -> tuple[tuple[float, float, float], float]:
        """Pose and speed predicted to ``t`` (a frame's stamp), the filter left as it is: its state stays at its last
        T265 sample, so a sample stamped before the frame but arriving after it (the T265's latency: a quarter of
        the samples on tatami, 4-9 ms) is still fused at its own time, not folded in as if it were the frame's."""
        kept = self.x, self.P, self.t, self.wheel
        self.predict_to(t)
        out = self.pose, self.speed
        self.x, self.P, self.t, self.wheel = kept
        return out

    def predict_to(self, t: float) -> None:
        """Predict the state to ``t`` in steps of at most ``MAX_STEP_S`` (a T265 gap is integrated as the frames
        through it would have been, each step with the command then at the wheels), and at most ``MAX_GAP_S``
        ahead."""
        if not self.initialised or self.t is None or t <= self.t:
            return
        t = min(t, self.t + MAX_GAP_S)
        n = max(1, math.ceil((t - self.t) / MAX_STEP_S - 1e-9))
        t0, dt = self.t, (t - self.t) / n
        for i in range(1, n + 1):
            self._step(t0 + i * dt if i < n else t, dt)

    def _step(self, t: float, dt: float) -> None:
        self.t = t
        x, y, yaw, v = (float(val) for val in self.x)
        c, s = math.cos(yaw), math.sin(yaw)
        a = math.exp(-dt / self.tau)
        v_new = self.k * self.throttle + (v - self.k * self.throttle) * a
        wheel0, cmd = self.wheel, self._commanded(t)
        self.wheel = cmd + (wheel0 - cmd) * math.exp(-dt / self.servo_tau)
        rate = self.yaw_rate + self._turn(0.5 * (wheel0 + self.wheel), v) - self.rate_ref
        self.x = np.array([x + v * c * dt, y + v * s * dt, math.remainder(yaw + rate * dt, math.tau), v_new])
        f = np.array([[1, 0, -v * s * dt, c * dt], [0, 1, v * c * dt, s * dt], [0, 0, 1, 0], [0, 0, 0, a]])
        q = np.diag([0.02 * dt, 0.02 * dt, 0.05 * dt, 0.5 * dt])  # process noise grows with dt
        self.P = f @ self.P @ f.T + q

    def update(self, pose: T265Pose) -> None:
        speed = pose.vx * math.cos(pose.yaw) + pose.vy * math.sin(pose.yaw)  # forward component
        z = np.array([pose.x, pose.y, pose.yaw, speed])
        if not np.all(np.isfinite(z)):
            self.skipped += 1
            return
        if self.initialised and pose.stamp_s - self.t > MAX_GAP_S:
            self.restarts += 1
            self.initialised = False
        if not self.initialised:
            self.x = z.copy()
            self.P = self.r_base * 4
            self.initialised, self.t = True, pose.stamp_s
            self.yaw_rate, self.rate_ref = pose.yaw_rate, self._turn(self.wheel, speed)
            return
        if pose.stamp_s < self.t:  # older than the last sample fused: out of order
            self.late += 1
            return
        self.predict_to(pose.stamp_s)
        self.yaw_rate, self.rate_ref = pose.yaw_rate, self._turn(self.wheel, float(self.x[3]))
        if pose.confidence <= 0:
            self.skipped += 1
            return
        r = self.r_base * (1.0 if pose.confidence >= 3 else 16.0)
        z[2] = self.x[2] + math.remainder(z[2] - self.x[2], math.tau)  # the yaw residual, wrapped
        self.x, self.P = kf_update(self.x, self.P, z, r, _H)
        self.x[2] = math.remainder(float(self.x[2]), math.tau)
        self.updates += 1
