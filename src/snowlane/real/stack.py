"""The car stack: one loop at the camera rate, from the latest frame to steering and throttle.

Each step: take the newest frame, fold the T265 samples that arrived into the speed/pose filter,
run the perception pipeline (desnowing + centreline DCNN -> c0..c3, d, phi), build the policy's
observation from those (never from the twin), run the policy, then clip and rate-limit the
command and hand it to the actuators. The watchdog stops the car when frames or odometry go
stale. It does not import the twin: everything comes from its devices.

Substitutions for policies trained on ground truth (measured by ``snowlane eval --inputs
perceived`` and by HIL sessions): d, phi and c0..c3 come from the DCNN instead of the twin's
geometry, v from the Kalman filter instead of the body's true speed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from snowlane.contract import observation as obs_contract
from snowlane.real.calibration import Calibration, CommandLimiter
from snowlane.real.devices import Command, Frame, T265Pose
from snowlane.real.estimator import SpeedPoseEstimator


@dataclass(frozen=True)
class WatchdogConfig:
    frame_timeout_s: float = 0.5
    """Stop when no new frame arrived for this long (the car's own clock)."""
    odom_timeout_s: float = 0.5
    """Stop when the newest T265 sample is this much older than the frame (device clock; T265 gaps
    last 0.1-0.3 s)."""

    def validate(self) -> None:
        if self.frame_timeout_s <= 0 or self.odom_timeout_s <= 0:
            raise ValueError("watchdog timeouts must be positive")


class Watchdog:
    def __init__(self, cfg: WatchdogConfig):
        cfg.validate()
        self.cfg = cfg
        self.last_frame: float | None = None
        self.last_odom: float | None = None
        self.tripped: str | None = None
        self.trips: list[dict] = []

    def frame(self, now: float) -> None:
        self.last_frame = now

    def odom(self, stamp_s: float) -> None:
        self.last_odom = stamp_s if self.last_odom is None else max(self.last_odom, stamp_s)

    def check(self, now: float, frame_stamp_s: float | None = None) -> str | None:
        """The reason the car must stop now ('frames' / 'odometry'), or None. Counts each new trip.

        ``now`` is the car's clock (frames that stop arriving); ``frame_stamp_s`` the device time
        of the frame in hand, against which the newest T265 sample is judged.
        """
        reason = None
        if self.last_frame is not None and now - self.last_frame > self.cfg.frame_timeout_s:
            reason = "frames"
        elif frame_stamp_s is None:  # between frames: odometry is judged at the next frame
            reason = "odometry" if self.tripped == "odometry" else None
        elif self.last_odom is not None and frame_stamp_s - self.last_odom > self.cfg.odom_timeout_s:
            reason = "odometry"
        if reason and reason != self.tripped:
            self.trips.append({"reason": reason, "t": now})
        self.tripped = reason
        return reason


@dataclass
class StackStats:
    frames: int = 0
    skipped_stale: int = 0
    compute_ms: list[float] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    """Per frame: the perception stages (prepare, desnow, dcnn) and the policy, ms."""
    speed_limited: int = 0
    """Frames whose throttle the curve speed limit cut."""


class CarStack:
    """``step(frame, poses, now) -> Command``; ``stop(now) -> Command`` when the watchdog says so."""

    def __init__(self, policy, calibration: Calibration | None = None, pipeline=None,
                 watchdog: WatchdogConfig | None = None, estimator: SpeedPoseEstimator | None = None,
                 map_aid=None, exciter=None, curve_lat_accel: float = 0.0):
        self.policy = policy
        self.curve_lat_accel = curve_lat_accel
        """With the map: cut the throttle above the speed at which the next metre's sharpest curve takes this
        lateral acceleration (m/s^2), brake 0.2 m/s above it (0: off)."""
        self.cal = calibration or Calibration()
        self.cal.validate()
        self.limiter = CommandLimiter(self.cal)
        self.pipeline = pipeline
        self.observation = getattr(policy, "observation", "state") if policy is not None else "none"
        if self.observation not in ("state", "image", "none"):
            raise ValueError(f"the car stack runs state or image policies, not {self.observation!r}")
        if policy is not None and pipeline is None:
            raise ValueError("a policy needs the perception pipeline (d, phi, c0..c3 come from the camera)")
        self.watchdog = Watchdog(watchdog or WatchdogConfig())
        self.kf = estimator or SpeedPoseEstimator()
        self.stats = StackStats()
        self.last_seq = -1
        self.last_inputs = np.zeros(obs_contract.STATE_DIM, np.float32)
        self.map_aid = map_aid
        """:class:`~snowlane.real.trackmap.MapAidedInputs`: the map inside junctions (None: perception only)."""
        self.last_perceived = None
        self.exciter = exciter
        """:class:`~snowlane.real.excite.Exciter`: an identification signal on the policy's commands (None: off)."""

    def reset(self) -> None:
        """A new episode (the car was put back at a start)."""
        if hasattr(self.policy, "reset"):
            self.policy.reset()
        if self.exciter is not None:
            self.exciter.reset()
        self.limiter.reset()
        self.kf.reset()

    def odometry(self, poses: list[T265Pose], now: float) -> None:
        for p in poses:
            self.kf.update(p)
            self.watchdog.odom(p.stamp_s)
            if self.map_aid is not None:  # every sample: at confidence 0 the velocity is noisier, not wrong
                self.map_aid.odometry(p.stamp_s, p.x, p.y, p.vx, p.vy)

    def step(self, frame: Frame, poses: list[T265Pose], now: float) -> Command | None:
        """The command for ``frame`` (None when it is not newer than the last one handled)."""
        self.odometry(poses, now)
        if frame.seq <= self.last_seq:
            self.stats.skipped_stale += 1
            return None
        t0 = time.perf_counter()
        self.last_seq = frame.seq
        self.watchdog.frame(now)
        pose, v = self.kf.at(frame.stamp_s)
        if self.policy is None:  # link benchmark: answer at once
            steering, throttle = 0.0, 0.0
        else:
            p = self.last_perceived = self.pipeline(frame.image)
            d, phi, coef, from_map = p.lateral_m, p.heading_rad, p.coefficients, False
            if self.map_aid is not None and self.kf.initialised:  # no pose yet: no place on the map either
                d, phi, coef, from_map = self.map_aid(pose, d, phi, coef, stamp_s=frame.stamp_s, speed=v)
            inputs = self.last_inputs = obs_contract.state_vector(d, phi, v, coef)
            obs = self._observation(p, frame.image, inputs)
            t_policy = time.perf_counter()
            steering, throttle = (float(a) for a in np.asarray(self.policy(obs)).reshape(-1)[:2])
            stages = {**getattr(self.pipeline, "last_ms", {}), "policy": (time.perf_counter() - t_policy) * 1e3}
            for name, ms in stages.items():
                self.stats.stage_ms.setdefault(name, []).append(ms)
            if self.exciter is not None:
                at_junction = self.map_aid is not None and self.map_aid.at_junction  # (not every map frame: the
                steering, throttle = self.exciter(steering, throttle, inputs, at_junction, frame.stamp_s)  # sharp ones too)
            if self.curve_lat_accel > 0 and self.map_aid is not None and self.kf.initialised:
                v_max = self.map_aid.speed_limit(self.curve_lat_accel)
                if v > v_max:
                    throttle = min(throttle, 0.0 if v < v_max + 0.2 else -0.3)
                    self.stats.speed_limited += 1
        reason = self.watchdog.check(now, frame.stamp_s)
        if reason:
            return self.stop(now, frame.stamp_s)
        steering, throttle = self.limiter(steering, throttle, frame.stamp_s)
        if hasattr(self.policy, "sent"):  # a policy that reads its last commands reads what was sent
            self.policy.sent((steering, throttle))
        self.kf.set_throttle(throttle)
        self.kf.set_steering(steering, frame.stamp_s)
        ms = (time.perf_counter() - t0) * 1e3
        self.stats.frames += 1
        self.stats.compute_ms.append(ms)
        return Command(steering, throttle, frame.stamp_s, frame.seq, {"compute_ms": ms})

    def _observation(self, perceived, image: np.ndarray, inputs: np.ndarray):
        """The policy's observation: the state vector, or (image policies) the frame at the policy's size with it."""
        if self.observation == "state":
            return inputs
        size = int(self.policy.image_size)
        seen = perceived.rectified if perceived.rectified is not None else image  # the twin's view, when calibrated
        img = seen if seen.shape[:2] == (size, size) else cv2.resize(seen, (size, size), interpolation=cv2.INTER_AREA)
        return obs_contract.image_observation(img, inputs)

    def warm_up(self, size: int = 224, frames: int = 3) -> None:
        """Run perception and the policy on blank frames before the first real one (the first inferences of a
        graph are slow: allocation, kernel choice), then forget them: no state of the stack changes."""
        if self.policy is None:
            return
        blank = np.zeros((size, size, 3), np.uint8)
        inputs = np.zeros(obs_contract.STATE_DIM, np.float32)
        for _ in range(frames):
            self.policy(self._observation(self.pipeline(blank), blank, inputs))
        self.last_perceived = None
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def stop(self, now: float, stamp_s: float = 0.0) -> Command:
        """Wheels straight, brake while moving, then neutral (JetRacer: negative throttle at rest reverses)."""
        throttle = -1.0 if self.kf.at(stamp_s)[1] > 0.1 else 0.0
        self.kf.set_throttle(0.0)
        self.kf.set_steering(0.0, stamp_s)
        self.limiter.reset()
        return Command(0.0, throttle, stamp_s, -1, {"watchdog": self.watchdog.tripped})

    def servo_esc(self, cmd: Command) -> tuple[float, float]:
        """Raw channel values for the emulated or hardware servo and ESC (NvidiaRacecar's mapping)."""
        return self.cal.servo(cmd.steering), self.cal.esc(cmd.throttle)
