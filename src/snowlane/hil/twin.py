"""The twin side of a HIL session: the env with emulated devices (:class:`TwinCore`) and its node.

:class:`TwinCore` is transport-free: ``step(servo, esc)`` advances one control period with the
servo/ESC models, the ESC failsafe and lane-event handling, and returns what the car's devices
would see (a camera frame, the T265 samples of the period). :class:`TwinNode` puts it on Zenoh in
lock-step or real-time clock mode.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np

from snowlane.hil.sched import check_priority, realtime
from snowlane.hil.stats import quiet_gc as _quiet_gc
from snowlane.real.devices import T265Pose
from snowlane.real.emulated import ActuatorEmulator, ActuatorProfile, CameraJitter, T265Emulator, T265Profile

TRUTH_LABELS = ("x", "y", "yaw", "v", "d", "phi", "steering_applied", "throttle_applied", "episode")
CLOCKS = ("lockstep", "realtime")


@dataclass(frozen=True)
class TwinConfig:
    """The twin's half of a session."""

    town: str = "alder"
    """Town (the test town by default: policies never trained there)."""
    seed: int = 700_000_000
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

    def validate(self) -> None:
        if self.duration_s <= 0 or self.failsafe_s <= 0:
            raise ValueError("duration_s and failsafe_s must be positive")
        if not 16 <= self.camera_size <= 1024:
            raise ValueError(f"camera_size must be in [16, 1024], got {self.camera_size}")
        self.actuators.validate()
        self.t265.validate()


class TwinCore:
    def __init__(self, cfg: TwinConfig):
        from snowlane.sim.env import LaneKeepingEnv

        cfg.validate()
        self.cfg = cfg
        self.env = LaneKeepingEnv(observation="state", town=cfg.town, snow=cfg.snow, friction=cfg.friction,
                                  hidden_markers=cfg.hidden_markers, width=cfg.camera_size, height=cfg.camera_size,
                                  max_episode_s=cfg.duration_s + 60.0)
        self.dt = self.env.config.physics.control_dt_s
        self.actuators = ActuatorEmulator(cfg.actuators)
        self.t265 = T265Emulator(cfg.t265, seed=cfg.seed)
        self.jitter = CameraJitter(cfg.camera_jitter_s, seed=cfg.seed + 1)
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
        self._new_episode()
        self.poses = self._poses(self._pose_now(), self._pose_now(), include_start=True)

    # ------------------------------------------------------------ episode handling
    def _new_episode(self) -> None:
        self.episode += 1
        self.env.reset(seed=self.cfg.seed + self.episode)
        self.t265.reset_origin()

    def _pose_now(self) -> np.ndarray:
        st = self.env.state
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        return np.array([st.x, st.y, st.yaw, st.vx * c - st.vy * s, st.vx * s + st.vy * c, st.yaw_rate])

    def _poses(self, a: np.ndarray, b: np.ndarray, include_start: bool = False) -> list[T265Pose]:
        """T265 samples at rate_hz in (t - dt, t], linearly interpolated between the two states."""
        out = []
        period = 1.0 / self.cfg.t265.rate_hz
        t0 = self.t - (0.0 if include_start else self.dt)
        while self._next_pose_t <= self.t + 1e-9:
            ts = self._next_pose_t
            w = 1.0 if include_start else min(max((ts - t0) / self.dt, 0.0), 1.0)
            yaw = a[2] + w * math.remainder(b[2] - a[2], math.tau)
            p = a + w * (b - a)
            sample = self.t265(ts, p[0], p[1], yaw, p[3], p[4], p[5])
            if sample is not None:
                out.append(sample)
            self._next_pose_t += period
        return out

    def frame(self) -> np.ndarray:
        return self.env.camera_image(snowy=True)

    def frame_stamp(self) -> float:
        return self.t + self.jitter()

    # ------------------------------------------------------------ one control period
    def step(self, servo_esc: tuple[float, float] | None) -> dict:
        """Advance one period with the command received for the current frame (None: none came)."""
        if servo_esc is not None:
            self.cmd, self.last_cmd_t = servo_esc, self.t
        steer, throttle = self.actuators(self.cmd[0], self.cmd[1], self.t)
        stale = self.last_cmd_t is not None and self.t - self.last_cmd_t > self.cfg.failsafe_s + 1e-9
        if stale and not self.failsafe:
            self.failsafe_trips.append({"t": self.t, "last_command_t": self.last_cmd_t,
                                        "brake_after_s": self.t - self.last_cmd_t})
        self.failsafe = stale
        v = self.env.state.vx
        if stale:  # the ESC's failsafe: brake while rolling, then neutral
            throttle = -1.0 if v > 0.05 else 0.0
        elif self.last_cmd_t is None:
            throttle = 0.0  # no command yet: the ESC idles
        before = self._pose_now()
        _, _, terminated, truncated, info = self.env.step(np.array([steer, throttle], np.float32))
        self.applied = (steer, throttle)
        self.steps += 1
        self.t = self.steps * self.dt
        self.lateral.append(info["lateral_error_m"])
        self.distance_m += abs(info["speed_mps"]) * self.dt
        truth = {"x": info["x"], "y": info["y"], "yaw": info["yaw"], "v": info["speed_mps"],
                 "d": info["lateral_error_m"], "phi": info["heading_error_rad"], "steering_applied": steer,
                 "throttle_applied": throttle, "episode": float(self.episode), "event": info["event"]}
        after = self._pose_now()
        if terminated or truncated:
            if info["event"] in self.events:
                self.events[info["event"]] += 1
            if info["event"] == "departure" and self.env.town.in_junction((info["x"], info["y"]), 0.5)[0]:
                self.departures_at_junctions += 1
            self._new_episode()
            self.poses = self._poses(before, after) + self._poses(self._pose_now(), self._pose_now(),
                                                                  include_start=True)
        else:
            self.poses = self._poses(before, after)
        return truth

    def track_map(self) -> tuple[np.ndarray, np.ndarray]:
        """The known track map of this episode: route centreline points every ~2 cm, junction flags."""
        xy = self.env.route.path.points()[::4]
        return xy, self.env.town.in_junction(xy)

    def summary(self) -> dict:
        e = np.asarray(self.lateral)
        return {"sim_s": self.t, "steps": self.steps, "episodes": self.episode + 1,
                "distance_m": self.distance_m, "rmse_m": float(np.sqrt(np.mean(e * e))) if len(e) else math.nan,
                "departures": self.events["departure"], "departures_at_junctions": self.departures_at_junctions,
                "collisions": self.events["collision"],
                "stalls": self.events["stall"], "goals": self.events["goal"],
                "failsafe_trips": len(self.failsafe_trips), "failsafe": self.failsafe_trips[:20],
                "town": self.cfg.town, "seed": self.cfg.seed}

    def close(self) -> None:
        self.env.close()


def run_inprocess(core: TwinCore, stack, steps: int) -> list[dict]:
    """The same session without Zenoh: every message still goes through the codecs (for the
    lock-step equivalence test and for quick local runs)."""
    from snowlane.hil import codec

    drops = codec.DropCounter()
    episode = -1
    truths = []
    for k in range(steps):
        if core.episode != episode:
            if episode >= 0:
                stack.reset()
            episode = core.episode
            if stack.map_aid is not None:
                stack.map_aid.set_map(codec.decode_map(codec.encode_map(*core.track_map(), core.t), drops))
        stamp = core.frame_stamp()
        frame = codec.decode_image(codec.encode_image(core.frame(), stamp), k, drops)
        poses = [codec.decode_pose(codec.encode_pose(p), p.seq, drops) for p in core.poses]
        cmd = stack.step(frame, [p for p in poses if p is not None], now=core.t)
        servo, esc = stack.servo_esc(cmd)
        got = codec.decode_command(codec.encode_command(servo, esc, cmd.stamp_s), drops)
        truths.append(core.step(got[:2]))
    return truths


@dataclass(frozen=True)
class TwinNodeConfig:
    """Arguments of ``snowlane hil twin``."""

    car_id: str = "jetracer"
    clock: str = "lockstep"
    """'lockstep' (advance only when the command for the frame arrived) or 'realtime' (wall-clock rate)."""
    lockstep_timeout_s: float = 1.0
    """Lock-step: wall seconds to wait for a command before stepping without one (the failsafe then acts)."""
    start_timeout_s: float = 120.0
    """Wall seconds to wait for the car to come alive."""
    car_lost_s: float = 3.0
    """End the session when the car has been gone this long (wall s) and the car stands still."""
    record: str = ""
    """Folder to record the session into (session.mcap + session.truth.mcap)."""
    summary: str = ""
    """Write the twin's summary JSON here."""
    progress: bool = True
    """Print a status line every second to stderr."""
    rt_priority: int = 10
    """SCHED_FIFO priority of Zenoh's threads (0: normal scheduling; physics and rendering always run
    on the normal scheduler); falls back to normal scheduling where the kernel refuses (see snowlane.hil.sched)."""

    def validate(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        if self.lockstep_timeout_s <= 0 or self.start_timeout_s <= 0 or self.car_lost_s <= 0:
            raise ValueError("lockstep_timeout_s, start_timeout_s and car_lost_s must be positive")
        check_priority(self.rt_priority)


class TwinNode:
    def __init__(self, twin: TwinConfig, node: TwinNodeConfig, link, faults=()):
        import threading

        import zenoh

        from snowlane.hil import codec
        from snowlane.hil.faults import FaultyPublisher
        from snowlane.hil.keys import Keys
        from snowlane.hil.link import Peers, guarded_subscriber, open_session

        node.validate()
        self.cfg, self.node = twin, node
        self.keys = k = Keys(node.car_id)
        self.codec = codec
        self.drops = codec.DropCounter()
        self.core = TwinCore(twin)
        self.session = open_session(link, "twin")
        self.token = self.session.liveliness().declare_token(k.alive("twin"))
        self.peers = Peers(self.session, k.all_alive)
        spec = {f.key: f for f in faults}
        unknown = set(spec) - {k.name(x) for x in (k.camera, k.odom, k.clock, k.truth, k.status("twin"), k.map,
                                                   k.imu)}
        if unknown:
            raise ValueError(f"twin publishes no key {sorted(unknown)}; faults on the car's keys go to 'hil car'")
        big = dict(congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self.pubs = {name: FaultyPublisher(self.session.declare_publisher(key, **big), spec.get(k.name(key)),
                                           seed=twin.seed + i + 10)
                     for i, (name, key) in enumerate((("camera", k.camera), ("odom", k.odom), ("clock", k.clock),
                                                      ("truth", k.truth), ("status", k.status("twin")),
                                                      ("map", k.map), ("imu", k.imu)))}
        self.lock = threading.Condition()
        self.cmd = None  # (servo, esc) latest accepted
        self.cmd_ref = -2
        self.cmd_new = False
        self.cmd_is_stop = False
        self.pub_wall: dict[int, int] = {}
        self.latency_ms: list[float] = []
        self.transport_ms: list[float] = []
        self.car_inputs = np.zeros(7, np.float32)
        self.cmd_sub = guarded_subscriber(self.session, k.cmd, self.drops, "cmd", self._on_cmd)
        self.in_sub = guarded_subscriber(self.session, k.inputs, self.drops, "policy/inputs", self._on_inputs)
        self.debug = {"desnowed": None, "attention": None}
        self.car_status: dict = {}
        self.status_sub = guarded_subscriber(self.session, k.status("car"), self.drops, "status/car", self._on_car_status)
        if node.record:  # what the car saw, for the recording only
            self.debug_subs = (
                guarded_subscriber(self.session, k.desnowed, self.drops, "debug/desnowed", self._on_desnowed),
                guarded_subscriber(self.session, k.attention, self.drops, "debug/attention", self._on_attention))
        self.recorder = None
        self.rrd = None
        self.true_coef = np.zeros(4)
        self.frame_seq = 0
        self.pose_seq = 0
        self._map_payload = None
        self.scheduling: dict = {}

    # ------------------------------------------------------------ callbacks (guarded: see link.guarded_subscriber)
    def _on_cmd(self, sample) -> None:
        now = time.time_ns()
        meta = self.codec.parse_attachment(sample.attachment)
        if meta is None:
            self.drops.drop("cmd", "attachment")
            return
        got = self.codec.decode_command(bytes(sample.payload), self.drops)
        if got is None:
            return
        with self.lock:
            if meta.ref >= 0 and meta.ref <= self.cmd_ref:
                self.drops.drop("cmd", "stale")  # a duplicate or an old, reordered command
                return
            if meta.ref >= 0:
                self.cmd_ref = meta.ref
                sent = self.pub_wall.get(meta.ref)
                if sent is not None:
                    self.latency_ms.append((now - sent) / 1e6)
                    self.transport_ms.append((now - sent) / 1e6 - meta.compute_us / 1e3)
            self.cmd = got[:2]
            self.cmd_is_stop = meta.ref < 0  # the car's watchdog stop answers no frame
            self.cmd_new = True
            self.lock.notify_all()

    def _on_inputs(self, sample) -> None:
        from snowlane.logs.messages import INPUT_LABELS

        arr = self.codec.decode_array(bytes(sample.payload), INPUT_LABELS, self.drops, "policy/inputs")
        if arr is not None:
            self.car_inputs = arr.astype(np.float32)

    def _on_car_status(self, sample) -> None:
        st = self.codec.decode_status(bytes(sample.payload), self.drops, "status/car")
        if st is not None:
            self.car_status = st

    def _on_desnowed(self, sample) -> None:
        f = self.codec.decode_image(bytes(sample.payload), 0, self.drops, "debug/desnowed")
        if f is not None:
            self.debug["desnowed"] = f.image

    def _on_attention(self, sample) -> None:
        a = self.codec.decode_mono(bytes(sample.payload), self.drops, "debug/attention")
        if a is not None:
            self.debug["attention"] = a

    # ------------------------------------------------------------ publishing
    def _publish(self) -> None:
        c, core = self.codec, self.core
        wall = time.time_ns()
        for p in core.poses:
            self.pose_seq += 1
            att = c.attachment(self.pose_seq, wall, episode=core.episode)
            self.pubs["odom"].put(c.encode_pose(p), att, core.t)
            self.pubs["imu"].put(c.encode_imu(p), att, core.t)
        self.pubs["clock"].put(c.encode_clock(core.t), c.attachment(core.steps, wall), core.t)
        self.frame_img = core.frame()
        self.true_coef = core.env.coefficients()
        payload = c.encode_image(self.frame_img, core.frame_stamp())
        with self.lock:
            self.pub_wall[self.frame_seq] = time.time_ns()
            self.pub_wall.pop(self.frame_seq - 300, None)
        # ref = the last T265 sample sent before this frame, so the car can wait for it
        self.pubs["camera"].put(payload, c.attachment(self.frame_seq, self.pub_wall[self.frame_seq], ref=self.pose_seq,
                                                      episode=core.episode), core.t)

    def _publish_map(self) -> None:
        """This route's map; encoded once per route, the 2 s reminders resend the same bytes."""
        core = self.core
        if self._map_payload is None or self._map_payload[0] != core.episode:
            self._map_payload = (core.episode, self.codec.encode_map(*core.track_map(), core.t))
        self.pubs["map"].put(self._map_payload[1],
                             self.codec.attachment(core.episode, time.time_ns(), episode=core.episode), core.t)
        self.map_sent = time.monotonic()

    def _status(self, state: str) -> dict:
        from snowlane.hil.stats import percentiles

        st = self.core.env.state
        out = {"node": "twin", "state": state, "t": self.core.t, "v": st.vx, "d": self.core.lateral[-1]
               if self.core.lateral else 0.0, "episode": self.core.episode, **{k: v for k, v in self.core.events.items()},
               "latency_ms": percentiles(self.latency_ms[-300:]), "drops": dict(self.drops),
               "car_alive": self.peers.is_alive("car"), "failsafe": self.core.failsafe}
        self.pubs["status"].put(self.codec.encode_status(out), self.codec.attachment(self.core.steps, time.time_ns()),
                                self.core.t)
        return out

    # ------------------------------------------------------------ the loop
    def run(self) -> dict:
        import sys

        node, core = self.node, self.core
        t0 = time.monotonic()
        while not self.peers.is_alive("car"):
            if time.monotonic() - t0 > node.start_timeout_s:
                raise RuntimeError(f"no car stack came alive on {self.keys.alive('car')} within "
                                   f"{node.start_timeout_s:.0f} s")
            time.sleep(0.02)
        if node.record:
            from pathlib import Path

            from snowlane.logs.recorder import SessionRecorder
            from snowlane.sim.task import LaneKeepingTask

            e = self.core.env
            self._reward_task = LaneKeepingTask(e.config.reward, e.town.lane_width_m, e.config.car.width_m,
                                                e.town.lane_width_m / 2, self.core.dt)
            self._prev_action = np.zeros(2)
            self._car_meta, self._car_trips, self._drops_seen = False, 0, {}

            self.recorder = SessionRecorder(Path(node.record) / "session.mcap", {
                "source": "hil", "twin": dataclasses.asdict(self.cfg), "node": dataclasses.asdict(node)})
            self.recorder.start_episode(0.0, town=self.cfg.town, seed=self.cfg.seed)
            from snowlane.logs.rerun_log import RerunRecorder

            self.rrd = RerunRecorder(Path(node.record) / "session.rrd")
            self._rrd_scene()
        _quiet_gc()
        self.scheduling = realtime(node.rt_priority)
        time.sleep(0.2)  # let the car's subscriptions settle
        self._publish_map()
        start = time.monotonic()
        last_status = 0.0
        lost_since = None
        ended = "duration"
        lockstep_timeouts = 0
        episode = core.episode
        while core.t < self.cfg.duration_s - 1e-9:
            self._publish()
            seq = self.frame_seq
            self.frame_seq += 1
            with self.lock:
                if node.clock == "lockstep":
                    deadline = time.monotonic() + node.lockstep_timeout_s
                    while not (self.cmd_new and (self.cmd_ref >= seq or self.cmd_is_stop)):
                        left = deadline - time.monotonic()
                        if left <= 0:
                            lockstep_timeouts += 1
                            break
                        self.lock.wait(left)
                else:  # wall-clock rate: step at the period's end with the newest command, however early it came
                    deadline = start + (core.steps + 1) * core.dt
                    while (left := deadline - time.monotonic()) > 0:
                        self.lock.wait(left)
                cmd = self.cmd if self.cmd_new else None
                self.cmd_new = False
            failsafe_before = len(core.failsafe_trips)
            truth = core.step(cmd)
            if self.recorder is not None:
                self._record(truth)
                self._events(failsafe_before)
            if core.episode != episode or time.monotonic() - self.map_sent > 2.0:
                self._publish_map()  # a new route, or a reminder for a car that came late
            if core.episode != episode and self.recorder is not None:
                self.recorder.end_episode(core.t, truth["event"])
                self.recorder.start_episode(core.t, seed=self.cfg.seed + core.episode)
                self._rrd_scene()
            episode = core.episode
            now = time.monotonic()
            if now - last_status >= 1.0:
                last_status = now
                s = self._status("running")
                if node.progress:
                    lat = s["latency_ms"]["p50"]
                    print(f"t {core.t:6.1f} s  v {s['v']:4.2f} m/s  d {s['d']:+.3f} m  episode {core.episode}  "
                          f"departures {core.events['departure']}  latency p50 "
                          f"{'-' if lat is None else f'{lat:.1f} ms'}  drops {sum(self.drops.values())}  "
                          f"car {'alive' if s['car_alive'] else 'LOST'}{'  FAILSAFE' if core.failsafe else ''}",
                          file=sys.stderr, flush=True)
            if self.peers.lost("car"):
                lost_since = lost_since or now
                if now - lost_since > node.car_lost_s and abs(core.env.state.vx) < 0.05:
                    ended = "car lost"
                    break
            else:
                lost_since = None
        return self._finish(ended, lockstep_timeouts, time.monotonic() - start)

    def _events(self, failsafe_before: int) -> None:
        """Failsafe trips, the car's watchdog trips and message drops, as recording events."""
        rec, core, car = self.recorder, self.core, self.car_status
        if len(core.failsafe_trips) > failsafe_before:
            rec.event("failsafe", core.t, **core.failsafe_trips[-1])
        if car.get("policy") and not self._car_meta:
            self._car_meta = True
            rec.main.w.add_metadata("car", {k: str(car.get(k, "")) for k in ("policy", "policy_sha256", "inputs")})
        trips = int(car.get("watchdog_trips") or 0)
        if trips > self._car_trips:
            rec.event("watchdog", core.t, reason=car.get("watchdog"), trips=trips)
            self._car_trips = trips
        drops = {**{f"twin:{k}": v for k, v in self.drops.items()},
                 **{f"car:{k}": v for k, v in (car.get("drops") or {}).items()}}
        new = {k: v - self._drops_seen.get(k, 0) for k, v in drops.items() if v > self._drops_seen.get(k, 0)}
        if new:
            rec.event("drop", core.t, **new)
            self._drops_seen = drops

    def _sent_command(self) -> tuple[float, float]:
        """The car's latest command in JetRacer units (its servo/ESC values over the nominal gains)."""
        a = self.cfg.actuators
        return self.core.cmd[0] / a.nominal_steering_gain, self.core.cmd[1] / a.nominal_throttle_gain

    def _car_rewards(self) -> dict:
        """Reward terms the car can compute itself: from its perceived d, phi, estimated v and its commands
        (the twin's task formula fed the car's inputs instead of the truth)."""
        from types import SimpleNamespace

        inp = self.car_inputs
        action = np.array(self._sent_command())
        proj = SimpleNamespace(lateral_m=float(inp[0]), heading_rad=float(inp[1]))
        state = SimpleNamespace(vx=float(inp[2]), up_z=1.0, slip_angle=0.0)
        dt = self.core.dt
        out = self._reward_task.outcome(proj, state, float(inp[2]) * math.cos(float(inp[1])) * dt, action,
                                        self._prev_action, False, self.core.steps)
        self._prev_action = action
        return out.terms

    def _rrd_scene(self) -> None:
        e = self.core.env
        self.rrd.log_scene(e.road_texture(), e.texture_frame, e.route.path.points()[::10], e.patches)

    def _record(self, truth: dict) -> None:
        from snowlane.logs.episode import cubic_pixels
        from snowlane.logs.recorder import StepRecord

        core = self.core
        rewards = self._car_rewards()
        if self.rrd is not None:
            cam = core.env.cam
            inp = self.car_inputs
            att = self.debug["attention"]
            if att is not None:
                att = att.astype(np.float32) / 255
            lat = self.latency_ms[-1] if self.latency_ms else None
            self.rrd.log_step(core.steps, core.t, image=self.frame_img, pose=(truth["x"], truth["y"], truth["yaw"]),
                              lane={"d": truth["d"], "phi": truth["phi"], "v": truth["v"], "d_perceived": inp[0],
                                    "phi_perceived": inp[1], "v_estimated": inp[2]},
                              command=self._sent_command(), applied=core.applied, rewards=rewards,
                              centerline_true_px=cubic_pixels(cam, self.true_coef),
                              centerline_perceived_px=cubic_pixels(cam, inp[3:7]),
                              desnowed=self.debug["desnowed"], attention=att, latency_ms=lat,
                              confidence=core.poses[-1].confidence if core.poses else 0.0)
        p = core.poses[-1] if core.poses else None
        odom = (p.x, p.y, p.yaw, p.vx, p.vy, p.yaw_rate) if p else (0.0,) * 6
        self.recorder.step(StepRecord(
            sim_time_s=core.t, step=core.steps, odom=odom, cmd_sent=self._sent_command(), cmd_applied=core.applied,
            inputs=self.car_inputs, reward_terms=rewards, frame=self.frame_img,
            truth={k: float(truth[k]) for k in ("x", "y", "yaw", "v", "d", "phi")} | {"vx": truth["v"], "vy": 0.0,
                                                                                     "yaw_rate": 0.0}))

    def _finish(self, ended: str, lockstep_timeouts: int, wall_s: float) -> dict:
        from snowlane.hil.stats import percentiles

        out = self.core.summary()
        out.update({"ended": ended, "clock": self.node.clock, "wall_s": wall_s, "lockstep_timeouts": lockstep_timeouts,
                    "latency_ms": percentiles(self.latency_ms), "transport_ms": percentiles(self.transport_ms),
                    "commands": len(self.latency_ms), "frames": self.frame_seq, "scheduling": self.scheduling,
                    "drops": self.drops.per_key(), "drop_reasons": dict(self.drops),
                    "faults": {n: p.counts for n, p in self.pubs.items() if p.spec is not None}})
        for _ in range(3):
            self._status("done")
            time.sleep(0.05)
        if self.recorder is not None:
            self.recorder.end_episode(self.core.t, ended)
            self.recorder.close()
            self.rrd.close()
            out["recording"] = str(self.recorder.path)
            out["rrd"] = str(self.rrd.path)
        if self.node.summary:
            from pathlib import Path

            Path(self.node.summary).write_text(json.dumps(out))
        return out

    def __enter__(self) -> TwinNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        from snowlane.hil.link import close_node

        close_node(self.token, self.session)
        self.core.close()
