"""The twin of a HIL session: the env with emulated devices (:class:`TwinCore`), transport-free.

``TwinCore.step(servo, esc)`` advances one control period with the servo/ESC models, the ESC
failsafe and lane-event handling, and leaves what the car's devices would see (a camera frame,
the T265 samples of the period). :class:`snowlane.hil.twin_node.TwinNode` puts it on Zenoh;
:func:`run_inprocess` runs it against a car stack in one process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from snowlane.contract.metrics import rmse
from snowlane.hil import codec
from snowlane.real.devices import T265Pose
from snowlane.seeds import HIL_SEED_BASE
from snowlane.sim.emulated import ActuatorEmulator, ActuatorProfile, CameraJitter, T265Emulator, T265Profile
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.reality import load_profile
from snowlane.sim.town import load_town


@dataclass(frozen=True)
class TwinConfig:
    """The twin's half of a session."""

    town: str = "alder"
    """Town (the test town by default: policies never trained there)."""
    seed: int = HIL_SEED_BASE
    """Session seed; episode k uses seed + k (HIL seeds sit apart from training and evaluation seeds)."""
    snow: str = "heavy"
    friction: float = 0.5
    hidden_markers: int = 2
    duration_s: float = 120.0
    """Sim seconds the session runs."""
    camera_size: int = 224
    """Camera frame side (px; jetcam's default 224x224)."""
    failsafe_s: float = 0.1
    """The ESC failsafe brakes when no command arrived for this long (sim time)."""
    camera_jitter_s: float = 0.002
    """Camera capture-time jitter (s, 1 sigma)."""
    actuators: ActuatorProfile = field(default_factory=ActuatorProfile)
    t265: T265Profile = field(default_factory=T265Profile)
    reality: str = ""
    """Reality profile the twin plays ('jetracer-tatami', 'random:<seed>', a file; the car never sees it): its car,
    camera and track, and its actuators, T265 and camera jitter in place of the flags above."""

    def profile(self):
        """The reality profile, or None for the plain twin with these flags' devices."""
        return load_profile(self.reality) if self.reality else None

    def validate(self) -> None:
        for name in ("duration_s", "failsafe_s", "friction", "camera_jitter_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)}")
        if self.duration_s <= 0 or self.failsafe_s <= 0:
            raise ValueError("duration_s and failsafe_s must be positive")
        if self.duration_s > 30 * 24 * 3600:
            raise ValueError(f"duration_s must be at most 30 days, got {self.duration_s}")
        load_town(self.town)  # an unknown town is named here, before any process starts
        if not 16 <= self.camera_size <= 1024:
            raise ValueError(f"camera_size must be in [16, 1024], got {self.camera_size}")
        self.actuators.validate()
        self.t265.validate()
        self.profile()


class TwinCore:
    def __init__(self, cfg: TwinConfig):
        cfg.validate()
        self.cfg = cfg
        self.reality = profile = cfg.profile()
        self.env = LaneKeepingEnv(observation="state", town=cfg.town, snow=cfg.snow, friction=cfg.friction,
                                  hidden_markers=cfg.hidden_markers, width=cfg.camera_size, height=cfg.camera_size,
                                  max_episode_s=cfg.duration_s + 60.0, reality=profile or "",
                                  reality_devices=False)  # the twin applies the devices to what it receives
        self.dt = self.env.config.physics.control_dt_s
        self.t265_profile = profile.t265 if profile else cfg.t265
        self.actuators = ActuatorEmulator(profile.actuators if profile else cfg.actuators,
                                          self.env.config.physics.physics_dt_s)  # called at every physics step
        self.t265 = T265Emulator(self.t265_profile, seed=cfg.seed)
        self.jitter = CameraJitter(profile.camera.jitter_s if profile else cfg.camera_jitter_s, seed=cfg.seed + 1)
        self._pending: list[T265Pose] = []  # samples on their way to the car (the T265's output latency)
        self.t = 0.0
        self.steps = 0
        self.episode = -1
        self.events: dict[str, int] = {"departure": 0, "collision": 0, "stall": 0, "goal": 0}
        self.departures_at_junctions = 0
        self.lateral: list[float] = []
        self.distance_m = 0.0
        self.last_cmd_t: float | None = None
        self.cmd = (0.0, 0.0)
        self.failsafe = False
        self.failsafe_trips: list[dict] = []
        self.applied = (0.0, 0.0)
        self._next_pose_t = 0.0
        self.episode_split: int | None = None
        """Where in ``poses`` the samples of a new episode begin (None: all of this episode)."""
        self._new_episode()
        self.env.renderer()  # the first route's road texture (~1 s) now, not in the first period of a real-time clock
        self.env.world.trace = []  # the car after every physics step, for the T265
        self.poses = self._poses([(0.0, self._pose_now())], include_start=True)

    # ------------------------------------------------------------ episode handling
    def _new_episode(self) -> None:
        self.episode += 1
        self.env.reset(seed=self.cfg.seed + self.episode)
        self.t265.reset_origin()

    def _pose_now(self) -> np.ndarray:
        return _world_pose(self.env.state)

    def _poses(self, knots: list[tuple[float, np.ndarray]], include_start: bool = False) -> list[T265Pose]:
        """T265 samples at rate_hz in (t - dt, t], linearly interpolated between the states at ``knots`` (the
        car after each physics step of the period: a T265 sees the motion inside a control period)."""
        out = self._pending
        period = 1.0 / self.t265_profile.rate_hz
        times = np.array([k[0] for k in knots])
        while self._next_pose_t <= self.t + 1e-9:
            ts = self._next_pose_t
            if include_start:
                p, yaw = knots[-1][1], knots[-1][1][2]
            else:
                j = int(np.clip(np.searchsorted(times, ts) - 1, 0, len(knots) - 2))
                (ta, a), (tb, b) = knots[j], knots[j + 1]
                w = min(max((ts - ta) / (tb - ta), 0.0), 1.0)
                yaw = a[2] + w * math.remainder(b[2] - a[2], math.tau)
                p = a + w * (b - a)
            sample = self.t265(ts, p[0], p[1], yaw, p[3], p[4], p[5])
            if sample is not None:
                out.append(sample)
            self._next_pose_t += period
        due = self.t - self.t265_profile.latency_s + 1e-9
        k = next((i for i, p in enumerate(out) if p.stamp_s > due), len(out))
        self._pending = out[k:]
        return out[:k]

    def frame(self) -> np.ndarray | None:
        """The camera frame of this period, or None when the camera dropped it."""
        img = self.env.camera_image(snowy=True)
        return None if self.env.frame_dropped else img

    def frame_stamp(self) -> float:
        return self.t + self.jitter()

    # ------------------------------------------------------------ one control period
    def step(self, servo_esc: tuple[float, float] | None) -> dict:
        """Advance one period with the command received for the current frame (None: none came)."""
        if servo_esc is not None:
            self.cmd, self.last_cmd_t = servo_esc, self.t
        stale = self.last_cmd_t is not None and self.t - self.last_cmd_t > self.cfg.failsafe_s + 1e-9
        if stale and not self.failsafe:
            self.failsafe_trips.append({"t": self.t, "last_command_t": self.last_cmd_t,
                                        "brake_after_s": self.t - self.last_cmd_t})
        self.failsafe = stale
        v = self.env.state.vx
        idle = self.last_cmd_t is None

        def actuate(s: float) -> tuple[float, float]:
            """The servo and the ESC at each physics step, ``s`` into the period (their dead time and lags act
            within it)."""
            steer, throttle = self.actuators(self.cmd[0], self.cmd[1], self.t + s)
            if stale:  # the ESC's failsafe: brake while rolling, then neutral
                throttle = -1.0 if v > 0.05 else 0.0
            elif idle:
                throttle = 0.0  # no command yet: the ESC idles
            self.applied = (steer, throttle)
            return steer, throttle

        a = self.actuators.profile
        sent = np.clip([self.cmd[0] / a.nominal_steering_gain, self.cmd[1] / a.nominal_throttle_gain], -1, 1)
        before = self._pose_now()
        _, _, terminated, truncated, info = self.env.step(sent.astype(np.float32), actuate=actuate)
        self.steps += 1
        self.t = self.steps * self.dt
        self.lateral.append(info["lateral_error_m"])
        self.distance_m += abs(info["speed_mps"]) * self.dt
        truth = {"x": info["x"], "y": info["y"], "yaw": info["yaw"], "v": info["speed_mps"],
                 "d": info["lateral_error_m"], "phi": info["heading_error_rad"], "steering_applied": self.applied[0],
                 "throttle_applied": self.applied[1], "episode": float(self.episode), "event": info["event"],
                 "progress_m": info["progress_m"], "route_length_m": info["route_length_m"],
                 "lane_width_m": info["lane_width_m"]}
        after = self._pose_now()
        h = self.env.config.physics.physics_dt_s
        knots = [(self.t - self.dt, before)] + [(self.t - self.dt + (i + 1) * h, _world_pose(st))
                                                 for i, (_, st) in enumerate(self.env.world.trace)] + [(self.t, after)]
        if terminated or truncated:
            if info["event"] in self.events:
                self.events[info["event"]] += 1
            if info["event"] == "departure" and self.env.town.in_junction((info["x"], info["y"]), 0.5)[0]:
                self.departures_at_junctions += 1
            ended = self._poses(knots)  # the old episode's last samples, before the tracker is re-initialised,
            ended += self._pending  # with those still on their way (the T265's latency): the car is put back, and
            self._pending = []  # a sample of the old route delivered in the new one would start it there
            self._new_episode()  # (after them: else the jump to the new start would count as distance for drift)
            self.poses = ended + self._poses([(self.t, self._pose_now())], include_start=True)
            self.episode_split = len(ended)
        else:
            self.poses = self._poses(knots)
            self.episode_split = None
        return truth

    def track_map(self) -> tuple[np.ndarray, np.ndarray]:
        """The known track map of this episode: route centreline points every ~2 cm, junction flags."""
        xy = self.env.route.path.points()[::4]
        return xy, self.env.town.in_junction(xy)

    def summary(self) -> dict:
        return {"sim_s": self.t, "steps": self.steps, "episodes": self.episode + 1,
                "distance_m": self.distance_m, "rmse_m": rmse(self.lateral),
                "departures": self.events["departure"], "departures_at_junctions": self.departures_at_junctions,
                "collisions": self.events["collision"],
                "stalls": self.events["stall"], "goals": self.events["goal"],
                "failsafe_trips": len(self.failsafe_trips), "failsafe": self.failsafe_trips[:20],
                "town": self.cfg.town, "seed": self.cfg.seed}

    def close(self) -> None:
        self.env.close()


def _world_pose(st) -> np.ndarray:
    """[x, y, yaw, vx, vy, yaw rate] with the velocity in the world frame (as a T265 reports it)."""
    c, s = math.cos(st.yaw), math.sin(st.yaw)
    return np.array([st.x, st.y, st.yaw, st.vx * c - st.vy * s, st.vx * s + st.vy * c, st.yaw_rate])


def run_inprocess(core: TwinCore, stack, steps: int, after_step=None) -> list[dict]:
    """The same session without Zenoh: every message still goes through the codecs (for the
    lock-step equivalence test, quick local runs and ``snowlane record``). ``after_step(truth, frame,
    frame_stamp, true_coef, stack)`` sees each period once it ran (frame None: the camera dropped it); a true
    answer from it ends the run there."""
    drops = codec.DropCounter()
    episode = -1
    truths = []
    for k in range(steps):
        poses = [codec.decode_pose(codec.encode_pose(p), p.seq, drops) for p in core.poses]
        if core.episode != episode:
            if episode >= 0:  # the old episode's last samples, then the reset (the car's episode tags do this)
                stack.odometry([p for p in poses[:core.episode_split] if p is not None], now=core.t)
                poses = poses[core.episode_split:]
                stack.reset()
            episode = core.episode
            if stack.map_aid is not None:
                stack.map_aid.set_map(codec.decode_map(codec.encode_map(*core.track_map(), core.t), drops))
        stamp, image = core.frame_stamp(), core.frame()
        coef = core.env.coefficients() if after_step is not None else None
        if image is None:  # the camera dropped this frame: the T265 samples still come, no frame, no answer
            stack.odometry([p for p in poses if p is not None], now=core.t)
            truths.append(core.step(None))
        else:
            frame = codec.decode_image(codec.encode_image(image, stamp), k, drops)
            cmd = stack.step(frame, [p for p in poses if p is not None], now=core.t)
            servo, esc = stack.servo_esc(cmd)
            got = codec.decode_command(codec.encode_command(servo, esc, cmd.stamp_s), drops)
            truths.append(core.step(got[:2]))
        if after_step is not None and after_step(truths[-1], image, stamp, coef, stack):
            break
    return truths
