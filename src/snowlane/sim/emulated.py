"""Emulated devices: the servo, the ESC, the T265 and the camera, each effect a small model.

Every model is a callable on sim time, composable with :class:`Chain`, seeded where random, and
has its own test. The twin (:mod:`snowlane.hil.twin`, and the env under a reality profile) applies the actuator chains to the
commands it receives and the T265 model to its true pose; the car sees only the results.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from snowlane.contract.devices import T265Pose


class DeadTime:
    """Output = input ``delay_s`` ago (holds the initial value until then; any value: a float, or a tuple of
    the channels that share the delay). Called every ``step_s``, an input
    comes out at the call nearest its due time (not the first one after it: no half-step bias)."""

    def __init__(self, delay_s: float, initial=0.0, step_s: float = 0.0):
        if delay_s < 0:
            raise ValueError(f"dead time must be >= 0, got {delay_s}")
        self.delay_s = delay_s
        self.queue: deque[tuple[float, float]] = deque()
        self.out = initial
        self.early = step_s / 2 if delay_s >= step_s / 2 else 0.0

    def __call__(self, u, t: float):
        q = self.queue
        if u != (q[-1][1] if q else self.out):  # an input equal to the last one changes nothing: not queued
            q.append((t, u))
        due = t - self.delay_s + self.early + 1e-9
        while q and q[0][0] <= due:
            self.out = q.popleft()[1]
        return self.out


class FirstOrderLag:
    """dy/dt = (u - y) / tau, exact for an input held over each step."""

    def __init__(self, tau_s: float, initial: float = 0.0):
        if tau_s < 0:
            raise ValueError(f"lag time constant must be >= 0, got {tau_s}")
        self.tau_s, self.y, self.t = tau_s, initial, None
        self._dt, self._decay = None, 1.0  # the decay of the last step length (the twin's steps repeat)

    def __call__(self, u: float, t: float) -> float:
        dt = 0.0 if self.t is None else t - self.t
        self.t = t
        if self.tau_s == 0:
            self.y = u
            return u
        if dt != self._dt:
            self._dt, self._decay = dt, math.exp(-dt / self.tau_s)
        self.y = u + (self.y - u) * self._decay
        return self.y


class RateLimit:
    """|dy/dt| <= rate (units per second)."""

    def __init__(self, rate: float, initial: float = 0.0):
        if rate <= 0:
            raise ValueError(f"rate limit must be positive, got {rate}")
        self.rate, self.y, self.t = rate, initial, None

    def __call__(self, u: float, t: float) -> float:
        dt = 0.0 if self.t is None else t - self.t
        self.t = t
        step = self.rate * dt
        self.y = min(max(u, self.y - step), self.y + step)
        return self.y


class Backlash:
    """Play of total width ``width``: the output follows only once the input has taken up the slack."""

    def __init__(self, width: float, initial: float = 0.0):
        if width < 0:
            raise ValueError(f"backlash width must be >= 0, got {width}")
        self.half, self.y = width / 2, initial

    def __call__(self, u: float, t: float) -> float:
        if u > self.y + self.half:
            self.y = u - self.half
        elif u < self.y - self.half:
            self.y = u + self.half
        return self.y


class Offset:
    """Adds a constant (a mis-trimmed servo horn)."""

    def __init__(self, offset: float):
        self.offset = offset

    def __call__(self, u: float, t: float) -> float:
        return u + self.offset


class Chain:
    """Applies models in order, then clips to [lo, hi]."""

    def __init__(self, *models, lo: float = -1.0, hi: float = 1.0):
        self.models, self.lo, self.hi = models, lo, hi
        self._calls = tuple(m.__call__ for m in models)  # bound once: the twin calls a chain at the physics rate

    def __call__(self, u: float, t: float) -> float:
        for call in self._calls:
            u = call(u, t)
        return min(max(u, self.lo), self.hi)


@dataclass(frozen=True)
class ActuatorProfile:
    """Servo and ESC of the emulated car (defaults: a stock JetRacer, measured figures where known)."""

    dead_time_s: float = 0.08
    """Command-to-motion dead time of both channels (s)."""
    servo_tau_s: float = 0.05
    """Servo first-order lag (s)."""
    servo_rate: float = 8.0
    """Servo slew rate (full-scale units per s; 0: no limit)."""
    servo_backlash: float = 0.02
    """Steering linkage play (full-scale units)."""
    steering_offset: float = 0.03
    """Mechanical mis-trim of the steering (full-scale units; the calibration file can cancel it)."""
    esc_tau_s: float = 0.12
    """ESC/motor first-order lag (s)."""
    nominal_steering_gain: float = -0.65
    """Servo value per unit of steering the twin assumes (NvidiaRacecar's default)."""
    nominal_throttle_gain: float = 0.8
    """ESC value per unit of throttle the twin assumes."""

    @property
    def neutral(self) -> bool:
        """Whether the servo and the ESC pass commands through unchanged."""
        return not any((self.dead_time_s, self.servo_tau_s, self.servo_rate, self.servo_backlash,
                        self.steering_offset, self.esc_tau_s))

    def validate(self) -> None:
        for name in ("dead_time_s", "servo_tau_s", "servo_backlash", "esc_tau_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"actuator {name} must be >= 0, got {getattr(self, name)}")
        if self.servo_rate < 0:
            raise ValueError(f"actuator servo_rate must be >= 0 (0: no limit), got {self.servo_rate}")


class ActuatorEmulator:
    """Raw servo/ESC channel values in -> the steering and throttle the twin's car executes.

    The models are those above, in this order: both channels through one :class:`DeadTime`, then the servo
    through :class:`RateLimit` (when ``servo_rate`` > 0), :class:`FirstOrderLag`, :class:`Backlash` and
    :class:`Offset`, and the ESC through its :class:`FirstOrderLag`, each clipped to [-1, 1] as a :class:`Chain`
    clips. They are fused into one method here (the twin calls it at the physics rate, three times a period:
    the chain of calls was 80 % of what a reality profile adds to a state step); ``reference_chain`` builds the
    composed models, and a test holds the two equal bit for bit."""

    def __init__(self, profile: ActuatorProfile, step_s: float = 0.0):
        """``step_s``: the interval at which the twin calls it (its physics step)."""
        profile.validate()
        p = self.profile = profile
        DeadTime(p.dead_time_s)  # its argument check
        self._delay, self._early = p.dead_time_s, (step_s / 2 if p.dead_time_s >= step_s / 2 else 0.0)
        self._queue: deque[tuple[float, tuple[float, float]]] = deque()
        self._out = (0.0, 0.0)
        self._rate, self._servo_tau, self._esc_tau = p.servo_rate, p.servo_tau_s, p.esc_tau_s
        self._half, self._offset = p.servo_backlash / 2, p.steering_offset
        self._t = None
        self._dt, self._servo_decay, self._esc_decay = None, 1.0, 1.0
        self._rate_y = self._lag_y = self._back_y = self._esc_y = 0.0

    def reference_chain(self, step_s: float = 0.0) -> tuple[DeadTime, Chain, Chain]:
        """The same emulator as composed models, fresh: (dead time, servo chain, ESC chain)."""
        p = self.profile
        rate = (RateLimit(p.servo_rate),) if p.servo_rate > 0 else ()
        return (DeadTime(p.dead_time_s, initial=(0.0, 0.0), step_s=step_s),
                Chain(*rate, FirstOrderLag(p.servo_tau_s), Backlash(p.servo_backlash), Offset(p.steering_offset)),
                Chain(FirstOrderLag(p.esc_tau_s)))

    def __call__(self, servo: float, esc: float, t: float) -> tuple[float, float]:
        """Raw channel values (the car's calibration applied) -> executed steering and throttle."""
        return self.apply(servo / self.profile.nominal_steering_gain, esc / self.profile.nominal_throttle_gain, t)

    def apply(self, steering: float, throttle: float, t: float) -> tuple[float, float]:
        """JetRacer steering and throttle in [-1, 1] -> what the servo and the ESC execute."""
        q, u = self._queue, (steering, throttle)
        if u != (q[-1][1] if q else self._out):  # DeadTime: an input equal to the last one is not queued
            q.append((t, u))
        due = t - self._delay + self._early + 1e-9
        while q and q[0][0] <= due:
            self._out = q.popleft()[1]
        s, th = self._out
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        if dt != self._dt:  # the lags' decay for this step length (the twin's steps repeat)
            self._dt = dt
            self._servo_decay = math.exp(-dt / self._servo_tau) if self._servo_tau else 1.0
            self._esc_decay = math.exp(-dt / self._esc_tau) if self._esc_tau else 1.0
        if self._rate > 0:  # RateLimit
            step = self._rate * dt
            lo, hi = self._rate_y - step, self._rate_y + step
            s = self._rate_y = min(max(s, lo), hi)
        if self._servo_tau:  # FirstOrderLag
            s = self._lag_y = s + (self._lag_y - s) * self._servo_decay
        if s > self._back_y + self._half:  # Backlash
            self._back_y = s - self._half
        elif s < self._back_y - self._half:
            self._back_y = s + self._half
        s = min(max(self._back_y + self._offset, -1.0), 1.0)  # Offset, then the chain's clip
        if self._esc_tau:
            th = self._esc_y = th + (self._esc_y - th) * self._esc_decay
        return s, min(max(th, -1.0), 1.0)


@dataclass(frozen=True)
class T265Profile:
    """Noise, drift, confidence drops and gaps of the emulated T265 (docs/reference.md)."""

    rate_hz: float = 200.0
    position_noise_m: float = 0.003
    """White noise on x, y (m, 1 sigma)."""
    yaw_noise_rad: float = 0.004
    velocity_noise_mps: float = 0.02
    yaw_rate_noise: float = 0.02
    accel_noise: float = 0.1
    """White noise on the acceleration (m/s^2)."""
    drift_fraction: float = 0.01
    """Random-walk drift: ~this fraction of distance travelled (1 sigma after the distance)."""
    yaw_drift_rad_per_m: float = 0.002
    confidence_drop_rate_hz: float = 0.05
    """Rate of confidence drops (to 1, sometimes 0) lasting ``drop_s``."""
    drop_s: float = 0.5
    gap_rate_hz: float = 0.05
    """Rate of pose gaps (no samples) lasting 0.1-0.3 s."""
    latency_s: float = 0.0
    """Output latency: a sample reaches the car this long after its stamp (s)."""

    def validate(self) -> None:
        if self.rate_hz <= 0:
            raise ValueError(f"T265 rate_hz must be positive, got {self.rate_hz}")
        for name in ("position_noise_m", "yaw_noise_rad", "velocity_noise_mps", "yaw_rate_noise", "accel_noise",
                     "drift_fraction",
                     "yaw_drift_rad_per_m", "confidence_drop_rate_hz", "drop_s", "gap_rate_hz", "latency_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"T265 {name} must be >= 0, got {getattr(self, name)}")


class T265Emulator:
    """True planar pose samples in, ``rs2_pose``-like samples out (with the profile's errors).

    Drift is a random walk in distance travelled, scaled so that its standard deviation per axis
    after the reference 25 m is drift_fraction * 25 m (the reported 25 cm after 25 m). Confidence
    drops raise the noise fourfold; gaps produce no samples at all.
    """

    REFERENCE_M = 25.0

    def __init__(self, profile: T265Profile, seed: int):
        profile.validate()
        self.p = profile
        self.rng = np.random.default_rng(seed)
        self.drift = np.zeros(2)
        self.yaw_drift = 0.0
        self.last_xy: np.ndarray | None = None
        self.drop_until = -1.0
        self.drop_level = 3
        self.gap_until = -1.0
        self.last_t: float | None = None
        self.last_v = (0.0, 0.0)
        self.seq = 0
        # per-metre sigma of the walk such that sigma(REFERENCE_M) = drift_fraction * REFERENCE_M
        self.walk_sigma = profile.drift_fraction * math.sqrt(self.REFERENCE_M)

    def reset_origin(self) -> None:
        """A re-initialised tracker (the car was put back at a start): drift starts again from zero."""
        self.drift[:] = 0.0
        self.yaw_drift = 0.0
        self.last_xy = None

    def __call__(self, t: float, x: float, y: float, yaw: float, vx: float, vy: float,
                 yaw_rate: float) -> T265Pose | None:
        p, rng = self.p, self.rng
        dt = 0.0 if self.last_t is None else max(t - self.last_t, 0.0)
        self.last_t = t
        xy = np.array([x, y])
        if self.last_xy is not None:
            dist = float(np.hypot(*(xy - self.last_xy)))
            if dist > 0:
                self.drift += rng.normal(0.0, self.walk_sigma * math.sqrt(dist), 2)
                self.yaw_drift += float(rng.normal(0.0, p.yaw_drift_rad_per_m * math.sqrt(dist)))
        self.last_xy = xy
        acc = ((vx - self.last_v[0]) / dt, (vy - self.last_v[1]) / dt) if dt > 0 else (0.0, 0.0)
        self.last_v = (vx, vy)
        if t >= self.gap_until and rng.random() < p.gap_rate_hz * dt:
            self.gap_until = t + float(rng.uniform(0.1, 0.3))
        if t < self.gap_until:
            return None
        if t >= self.drop_until and rng.random() < p.confidence_drop_rate_hz * dt:
            self.drop_until = t + p.drop_s
            self.drop_level = 0 if rng.random() < 0.2 else 1
        confidence = self.drop_level if t < self.drop_until else 3
        noise = 1.0 if confidence == 3 else 4.0
        n = rng.normal(0.0, 1.0, 8) * noise
        self.seq += 1
        return T265Pose(
            stamp_s=t, x=x + self.drift[0] + p.position_noise_m * n[0], y=y + self.drift[1] + p.position_noise_m * n[1],
            yaw=math.remainder(yaw + self.yaw_drift + p.yaw_noise_rad * n[2], math.tau),
            vx=vx + p.velocity_noise_mps * n[3], vy=vy + p.velocity_noise_mps * n[4],
            yaw_rate=yaw_rate + p.yaw_rate_noise * n[5], confidence=confidence, seq=self.seq,
            ax=acc[0] + p.accel_noise * n[6], ay=acc[1] + p.accel_noise * n[7])


class CameraJitter:
    """Capture-time jitter: each frame's stamp and send time are late by |N(0, sigma)|, seeded."""

    def __init__(self, sigma_s: float, seed: int):
        if sigma_s < 0:
            raise ValueError(f"camera jitter must be >= 0, got {sigma_s}")
        self.sigma_s = sigma_s
        self.rng = np.random.default_rng(seed)

    def __call__(self) -> float:
        return abs(float(self.rng.normal(0.0, self.sigma_s))) if self.sigma_s > 0 else 0.0
