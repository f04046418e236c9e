"""The car side of a HIL session: the car stack on emulated devices that Zenoh feeds.

:class:`ZenohOdometry` and :class:`ZenohActuators` implement the odometry and actuator interfaces
of :mod:`snowlane.real.devices`; :class:`ZenohCamera` hands each newest valid frame to the frame thread
(a blocking ``recv``, not the polled ``Camera.latest``). The twin publishes no ground truth.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from snowlane.agents.registry import make_policy, policy_hash
from snowlane.hil import codec
from snowlane.hil.clock import LockstepClock
from snowlane.hil.faults import FaultyPublisher
from snowlane.hil.keys import Keys
from snowlane.hil.link import ChannelReader, NewestReader, Peers, close_node, declare_node, guarded_subscriber, new_sender, open_session
from snowlane.hil.sched import check_positive, check_priority, realtime
from snowlane.hil.stats import percentiles
from snowlane.hil.stats import quiet_gc as _quiet_gc
from snowlane.logs.messages import INPUT_LABELS
from snowlane.perception.centerline import load_centerline
from snowlane.perception.pipeline import ENGINES, PerceptionPipeline
from snowlane.perception.rectify import CameraCalibration
from snowlane.real.calibration import Calibration
from snowlane.real.devices import Command, Frame, T265Pose
from snowlane.real.excite import ExciteConfig, Exciter
from snowlane.real.gamepad import GamepadPolicy, Joystick
from snowlane.real.stack import CarStack, WatchdogConfig
from snowlane.real.trackmap import MapAidedInputs

GAMEPAD = "gamepad"
LOCKSTEP_WAIT_S = 5.0
"""How long a lock-step car waits for a frame's T265 samples or a new route's map (a real-time car: 0.25 and 0.5 s).
The sim waits with it, so a loaded machine's late message changes nothing; only one lost for good (an injected
drop) runs into it."""


FRAME_JUMP = 90
"""Frames (3 s at 30 Hz) a frame's number may run ahead of the last one before it must be confirmed."""
POSE_JUMP = 400
"""T265 samples (2 s at 200 Hz) likewise."""
EPISODE_JUMP = 8
"""Episodes a message may claim beyond the car's current one (a forged episode number is refused)."""
STAMP_JUMP_S = 1.0
"""Device seconds a frame's or T265 sample's stamp may jump from its stream's newest, either way, before it must
be confirmed (codec.StampGate): three times the T265 emulation's longest gap (0.3 s), 30 frame periods."""


class ZenohCamera(NewestReader):
    """The newest valid frame: each frame is checked as it arrives and only one that passes (the twin's, in
    order) replaces the one waiting, so forged frames cannot push a real one out and a late frame never
    replaces a newer one. :meth:`recv` gives ``(meta, frame)``."""

    def __init__(self, session, key: str, drops: codec.DropCounter, accept=None):
        super().__init__(session, key, drops, "camera/image", codec.decode_image, accept=accept,
                         guard=codec.SequenceGuard(FRAME_JUMP), stamps=codec.StampGate(STAMP_JUMP_S, STAMP_JUMP_S))


class ZenohOdometry(ChannelReader):
    """T265 samples in order with the episode they belong to (a ring channel, not a FIFO, so a
    stalled car loses its oldest samples instead of blocking the link; no 200 Hz callback on Zenoh's
    receive thread competing with perception for the GIL). The car's odometry thread blocks in
    :meth:`recv` and hands each sample to :meth:`take`; whoever updates the filter drains the queue."""

    def __init__(self, session, key: str, drops: codec.DropCounter, capacity: int = 2000, accept=None):
        super().__init__(session, key, drops, "t265/odom", codec.decode_pose, capacity, accept=accept,
                         guard=codec.SequenceGuard(POSE_JUMP), stamps=codec.StampGate(STAMP_JUMP_S, STAMP_JUMP_S))
        self.lock = threading.Condition()
        self.queue: deque[tuple[int, T265Pose]] = deque(maxlen=capacity)
        self.last_seq = 0
        self.stalled_at = -1
        """The newest sample when a wait last timed out."""
        self.timeouts = 0

    def take(self, sample) -> None:
        """Decode and queue one sample (dropped and counted when bad or stale; never raises)."""
        got = self.decode(sample)
        if got is None:
            return
        meta, p = got
        with self.lock:
            self.last_seq = meta.seq
            self.queue.append((meta.episode, p))
            self.lock.notify_all()

    def wait_for(self, seq: int, timeout: float) -> bool:
        """Wait until the sample numbered ``seq`` (or a later one) was taken; False on timeout (it was
        lost). After a timeout it returns at once until a new sample comes: with the T265 silent the
        watchdog must act, not a wait on every frame."""
        with self.lock:
            if self.last_seq == self.stalled_at:
                return self.last_seq >= seq
            if self.lock.wait_for(lambda: self.last_seq >= seq, timeout):
                return True
            self.stalled_at = self.last_seq
            self.timeouts += 1
            return False

    def drain(self) -> list[tuple[int, T265Pose]]:
        with self.lock:
            out = list(self.queue)
            self.queue.clear()
        return out


class ZenohMap(ChannelReader):
    """The newest track map and the episode it belongs to. Maps are decoded on a thread of ours, not on
    Zenoh's receive thread (:meth:`run`; the decode is bounded, see ``codec.map_points``). The twin
    repeats the map every 2 s: a repeat of the map in hand is counted in ``reminders``; a different map
    for the same episode, or one for an episode far ahead, is dropped and counted."""

    def __init__(self, session, key: str, drops: codec.DropCounter, accept=None, episode_now=lambda: -1):
        super().__init__(session, key, drops, "map", lambda data, seq, drops: bytes(data), capacity=2, accept=accept)
        self.lock = threading.Condition()
        self.map, self.episode, self.payload, self.reminders = None, -1, b"", 0
        self.episode_now = episode_now

    def take(self, sample) -> None:
        got = self.decode(sample)
        if got is None:
            return
        meta, payload = got
        with self.lock:
            if meta.episode == self.episode:
                if payload == self.payload:
                    self.reminders += 1
                else:
                    self.drops.drop("map", "conflict")
                return
            if meta.episode < self.episode or meta.episode > max(self.episode, self.episode_now()) + EPISODE_JUMP:
                self.drops.drop("map", "episode")
                return
        track = codec.decode_map(payload, self.drops)
        if track is not None:
            with self.lock:
                self.map, self.episode, self.payload = track, meta.episode, payload
                self.lock.notify_all()

    def wait_for(self, episode: int, timeout: float):
        with self.lock:
            self.lock.wait_for(lambda: self.episode >= episode, timeout)
            return self.map if self.episode == episode else None


class ZenohActuators:
    """Publishes raw servo/ESC channel values (the calibration's mapping) with the frame they answer."""

    def __init__(self, publisher, stack, sender: int = 0):
        self.pub, self.stack, self.seq, self.sender = publisher, stack, 0, sender
        self.last = None
        """The last command sent, as put's arguments (:meth:`repeat`)."""
        self.repeats = 0

    def write(self, cmd: Command) -> None:
        servo, esc = self.stack.servo_esc(cmd)
        self.seq += 1
        compute_us = int(cmd.info.get("compute_ms", 0.0) * 1e3)
        self.last = (codec.encode_command(servo, esc, cmd.stamp_s),
                     codec.attachment(self.seq, time.time_ns(), cmd.frame_seq, compute_us, sender=self.sender), cmd.stamp_s)
        self.pub.put(*self.last)

    def repeat(self) -> None:
        """The last command again, the same bytes (lock-step: one lost on the way is made good; the twin drops a
        copy of one it has)."""
        if self.last is not None:
            self.repeats += 1
            self.pub.put(*self.last)


@dataclass(frozen=True)
class CarNodeConfig:
    """Arguments of ``snowlane hil car``."""

    policy: str = "ar-cadpg"
    """ddpg, ar-ddpg, ar-rdpg, ar-cadpg, stanley, pure-pursuit, a checkpoint path, 'gamepad' (a person drives),
    or 'none' (link benchmark)."""
    car_id: str = "jetracer"
    calibration: str = ""
    """Calibration JSON (steering_gain, steering_offset, throttle_gain, limits); empty: JetRacer defaults."""
    desnow: bool = False
    """Desnow frames before the centreline DCNN. Off by default: it costs ~20 ms of the 33 ms frame on one core and
    does not earn it (docs/hil.md: closed-loop RMSE and departures, and the DCNN's error on twin and tatami frames,
    are the same or better without it)."""
    inputs: str = "perception+map"
    """d, phi, c0..c3 from 'perception' only, or 'perception+map': the T265 pose against the known
    track map inside junctions (where the camera cannot see which way the route turns), drift
    corrected by perception elsewhere."""
    frame_timeout_s: float = 0.5
    """Watchdog: stop when no frame came for this long (s)."""
    lockstep: bool = False
    """The twin runs the lock-step clock (``hil twin --clock lockstep``; ``hil session`` sets it): it advances only
    on the car's answers, so a frame that is late on the wall clock is a slow twin with the sim paused, not a dead
    camera, and the frame watchdog trips only once the twin's liveliness token is gone (and only while the twin's
    status says it runs that clock too: :meth:`CarNode._lockstep`). A real car: False."""
    odom_timeout_s: float = 0.5
    """Watchdog: stop when no T265 sample came for this long (s)."""
    start_timeout_s: float = 120.0
    """Wall seconds to wait for the twin."""
    debug_images: bool = False
    """Also publish the desnowed frame and the attention map (for the session recording)."""
    summary: str = ""
    """Write the car's summary JSON here."""
    rt_priority: int = 10
    """SCHED_FIFO priority of Zenoh's threads (0: normal scheduling; perception and the policy always run
    on the normal scheduler); falls back to normal scheduling where the kernel refuses (see snowlane.hil.sched)."""
    excite: bool = False
    """Superimpose the identification signal (snowlane.real.excite) on the policy's commands."""
    centerline_weights: str = ""
    """Centreline DCNN weights (default: the shipped ones; 'snowlane fine-tune perception' writes adapted ones)."""
    camera_calibration: str = ""
    """The camera's calibration (``snowlane camera calibrate``): perception and image policies see frames
    rectified to the twin's camera (empty: frames as they come)."""
    gamepad_device: str = "/dev/input/js0"
    """The pad that policy 'gamepad' reads (Linux joystick API)."""
    excite_seed: int = 0
    """Seed of the identification signal."""
    engine: str = "onnx"
    """Inference engine of the perception nets and a learned policy: 'onnx' (ONNX Runtime, the exported graphs,
    faster on this CPU) or 'torch'."""
    curve_lat_accel: float = 1.0
    """Curve speed limit (with the map; not for 'gamepad'): above the speed at which the sharpest curve of the
    next metre takes this lateral acceleration (m/s^2), the throttle is cut, and braked 0.2 m/s above it; the
    policies were trained without the servo's and ESC's delays, which a fast sharp turn shows. 0: off."""

    def validate(self) -> None:
        if self.inputs not in ("perception", "perception+map"):
            raise ValueError(f"inputs must be 'perception' or 'perception+map', got {self.inputs!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        check_positive(self, ("frame_timeout_s", "odom_timeout_s", "start_timeout_s"))
        if not (math.isfinite(self.curve_lat_accel) and self.curve_lat_accel >= 0):
            raise ValueError(f"curve_lat_accel must be a finite number >= 0 (0: off), got {self.curve_lat_accel}")
        check_priority(self.rt_priority)
        for name in ("calibration", "camera_calibration", "centerline_weights"):
            path = getattr(self, name)
            if path and not Path(path).is_file():
                raise ValueError(f"{name} {path}: " + ("is a folder, not a file" if Path(path).is_dir() else "no such file"))
        if self.calibration:
            Calibration.load(self.calibration)

    def preflight(self) -> None:
        """Everything a car node would load, loaded once here (``hil session`` calls it before any process
        starts, so a bad policy file or calibration is named at once, not after the twin's start timeout)."""
        self.validate()
        if self.policy != GAMEPAD:
            make_policy(self.policy)  # torch is enough to check the file; the engine builds its graph at start
        if self.camera_calibration:
            CameraCalibration.load(self.camera_calibration)
        if self.centerline_weights:
            load_centerline(self.centerline_weights)


def build_stack(cfg: CarNodeConfig, gamepad=None) -> CarStack:
    """The car stack a :class:`CarNodeConfig` describes (policy, calibration, perception, map aid, excitation).
    Policy 'gamepad' drives by the pad at ``cfg.gamepad_device``, or by ``gamepad() -> (steering, throttle)``."""
    cfg.validate()
    cal = Calibration.load(cfg.calibration) if cfg.calibration else Calibration()
    if cfg.policy == GAMEPAD:
        policy = GamepadPolicy(gamepad) if gamepad is not None else GamepadPolicy.from_joystick(Joystick(cfg.gamepad_device))
    else:
        policy = make_policy(cfg.policy, cfg.engine)
    pipeline = PerceptionPipeline(centerline_weights=cfg.centerline_weights, desnow=cfg.desnow, threads=1,
                                  camera_calibration=cfg.camera_calibration, engine=cfg.engine) \
        if policy is not None else None
    aid = MapAidedInputs() if cfg.inputs == "perception+map" and policy is not None else None
    exciter = Exciter(ExciteConfig(seed=cfg.excite_seed)) if cfg.excite and policy is not None else None
    return CarStack(policy, cal, pipeline, WatchdogConfig(cfg.frame_timeout_s, cfg.odom_timeout_s), map_aid=aid,
                    exciter=exciter, curve_lat_accel=0.0 if cfg.policy == GAMEPAD else cfg.curve_lat_accel)


class CarNode:
    def __init__(self, cfg: CarNodeConfig, link, faults=()):


        self.cfg = cfg
        self.keys = k = Keys(cfg.car_id)
        self.stack = build_stack(cfg)
        self.policy_hash = "" if cfg.policy == GAMEPAD else policy_hash(cfg.policy)
        aid = self.stack.map_aid
        spec = {f.key: f for f in faults}
        unknown = set(spec) - {"cmd", "policy/inputs", "status/car"}
        if unknown:
            raise ValueError(f"the car publishes no key {sorted(unknown)}; faults on the twin's keys go to 'hil twin'")
        self.drops = codec.DropCounter()
        self.session = open_session(link, "car")
        self.sender = new_sender()
        self.peers = Peers(self.session, k.all_alive)
        from_twin = self.peers.sends("twin")
        self.camera = ZenohCamera(self.session, k.camera, self.drops, accept=from_twin)
        self.odometry = ZenohOdometry(self.session, k.odom, self.drops, accept=from_twin)
        self.last_frame_stamp = 0.0
        self.scheduling: dict = {}
        self.lock = threading.RLock()
        """Guards the stack, the actuators and the episode, which the frame, odometry and main threads share."""
        self.stopping = threading.Event()
        self.failure: BaseException | None = None  # raised in a worker thread, re-raised by run()
        self.episode = -1
        self.track = ZenohMap(self.session, k.map, self.drops, from_twin, lambda: self.episode) \
            if aid is not None else None
        block = dict(congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self.cmd_pub = FaultyPublisher(self.session.declare_publisher(k.cmd, **block), spec.get("cmd"), seed=11)
        self.actuators = ZenohActuators(self.cmd_pub, self.stack, self.sender)
        self.inputs_pub = FaultyPublisher(self.session.declare_publisher(k.inputs), spec.get("policy/inputs"), seed=12)
        self.status_pub = FaultyPublisher(self.session.declare_publisher(k.status("car")), spec.get("status/car"), 13)
        self.debug_pubs = (self.session.declare_publisher(k.desnowed), self.session.declare_publisher(k.attention)) \
            if cfg.debug_images else None
        self.twin_state = {}
        self.routes_without_map = 0
        """Routes whose map did not come in time (driven on perception alone)."""
        self.status_sub = guarded_subscriber(self.session, k.status("twin"), self.drops, "status/twin",
                                             self._on_twin_status, accept=from_twin)
        self.stack.warm_up()  # before the twin can see the car: its first frames are answered in time
        self.token = declare_node(self.session, k, "car", self.sender)

    def _debug(self, frame: Frame) -> None:
        att = codec.attachment(frame.seq, time.time_ns(), sender=self.sender)
        p = self.stack.last_perceived
        if p is not None and p.desnowed is not None:
            self.debug_pubs[0].put(codec.encode_image(p.desnowed, frame.stamp_s), attachment=att)
        fn = getattr(self.stack.policy, "attention_map", None)
        a = fn() if fn else None
        if a is not None:
            a = np.asarray(a, np.float32).reshape(a.shape[-2], a.shape[-1])
            self.debug_pubs[1].put(codec.encode_image((np.clip(a, 0, 1) * 255).astype(np.uint8), frame.stamp_s),
                                   attachment=att)

    def _on_twin_status(self, sample, meta) -> None:
        st = codec.decode_status(bytes(sample.payload), self.drops, "status/twin")
        if st is not None:
            self.twin_state = st

    def _status(self, state: str) -> dict:

        s = self.stack.stats
        out = {"node": "car", "state": state, "policy": self.cfg.policy, "policy_sha256": self.policy_hash,
               "inputs": self.cfg.inputs, "desnow": self.cfg.desnow, "engine": self.cfg.engine, "frames": s.frames,
               "skipped_stale": s.skipped_stale,
               "compute_ms": percentiles(s.compute_ms), "watchdog_trips": len(self.stack.watchdog.trips),
               "watchdog": self.stack.watchdog.tripped, "drops": dict(self.drops)}
        self.status_pub.put(codec.encode_status(out), codec.attachment(s.frames, time.time_ns(), sender=self.sender))
        return out

    # ------------------------------------------------------------ shared by the threads (hold self.lock)
    def _new_episode(self, episode: int) -> None:
        """The twin put the car back at a start: reset the stack and take this route's map."""
        if self.episode >= 0:
            self.stack.reset()
        self.episode = episode
        if self.track is not None:
            track = self.track.wait_for(episode, self._wait_s(0.5))
            if track is not None:
                self.stack.map_aid.set_map(track)
            else:
                self.stack.map_aid.set_map(None)  # no map for this route: perception only
                self.routes_without_map += 1

    def _consume_odometry(self, now: float) -> None:
        """Fold the queued T265 samples into the filter, in order; a sample of a newer episode resets first."""
        for episode, pose in self.odometry.drain():
            if episode > self.episode + EPISODE_JUMP and self.episode >= 0:
                self.drops.drop("t265/odom", "episode")
                continue
            if episode > self.episode:
                self._new_episode(episode)
            self.stack.odometry([pose], now)

    # ------------------------------------------------------------ the frame thread
    def _frames(self) -> None:
        """Camera -> perception -> policy -> command, for each newest frame as it comes."""

        while True:
            got = self.camera.recv()  # the newest valid frame not yet answered
            if self.stopping.is_set():
                return
            if got is None:
                continue
            meta, frame = got
            if self.episode >= 0 and meta.episode > self.episode + EPISODE_JUMP:
                self.drops.drop("camera/image", "episode")
                continue
            if meta.ref > 0:  # the T265 samples sent before the frame (late ones would make a lock-step
                # session differ from the in-process run)
                self.odometry.wait_for(meta.ref, self._wait_s(0.25))
            with self.lock:
                now = time.monotonic()
                self._consume_odometry(now)
                if meta.episode > self.episode:
                    self._new_episode(meta.episode)
                cmd = self.stack.step(frame, [], now)
                self.last_frame_stamp = frame.stamp_s
                if cmd is None:
                    continue
                self.actuators.write(cmd)
                inputs = self.stack.last_inputs
            self.inputs_pub.put(codec.encode_array(inputs, INPUT_LABELS), codec.attachment(frame.seq, time.time_ns(), sender=self.sender),
                                frame.stamp_s)
            if self.debug_pubs is not None:
                self._debug(frame)

    # ------------------------------------------------------------ the map thread
    def _maps(self) -> None:
        while True:
            sample = self.track.recv()
            if self.stopping.is_set():
                return
            self.track.take(sample)

    # ------------------------------------------------------------ the odometry thread
    def _odometry(self) -> None:
        """Each T265 sample into the filter as it comes (200 Hz), not all at once when a frame arrives."""
        while True:
            sample = self.odometry.recv()
            if self.stopping.is_set():
                return
            self.odometry.take(sample)
            with self.lock:
                self._consume_odometry(time.monotonic())

    def _guarded(self, fn) -> None:
        try:
            fn()
        except BaseException as e:  # noqa: BLE001  (re-raised by the supervisor)
            self.failure = e

    def _lockstep(self) -> bool:
        """Whether frames are waited for as long as the twin lives: only when this car was started for a lock-step
        session (``--lockstep``) and the twin's own status does not say it runs real time. A car facing a real-time
        twin keeps its frame watchdog on the wall clock, whatever it was told; one whose twin is gone trips it (the
        supervisor's ``peers.lost``). Before the twin's first status (sent after its first step, then every second)
        a lock-step car waits as well: a loaded twin's second frame can come 0.5 s after the first, and a stop then
        made a lock-step session differ from its in-process run."""
        return self.cfg.lockstep and self.twin_state.get("clock", "lockstep") == "lockstep"

    def _wait_s(self, realtime_s: float) -> float:
        """How long to wait for a frame's T265 samples or a route's map: :data:`LOCKSTEP_WAIT_S` for a car started
        for a lock-step session unless the twin says it runs real time — also before the twin's first status,
        which comes after the first frame (the first route's map and first samples would otherwise be waited for
        on the real-time clock, and a loaded machine could change the drive); ``realtime_s`` otherwise. A wait
        ends as soon as what it waits for arrives, so only a message lost for good waits the longer time."""
        return LOCKSTEP_WAIT_S if self.cfg.lockstep and self.twin_state.get("clock", "lockstep") == "lockstep" \
            else realtime_s

    # ------------------------------------------------------------ the supervisor (main thread)
    def run(self) -> dict:
        t0 = time.monotonic()
        while not self.peers.is_alive("twin"):
            if time.monotonic() - t0 > self.cfg.start_timeout_s:
                raise RuntimeError(f"no twin came alive on {self.keys.alive('twin')} within "
                                   f"{self.cfg.start_timeout_s:.0f} s")
            time.sleep(0.02)
        _quiet_gc()
        self.scheduling = realtime(self.cfg.rt_priority)
        workers = [(self._frames, "car-frames"), (self._odometry, "car-odometry")]
        if self.track is not None:
            workers.append((self._maps, "car-maps"))
        threads = [threading.Thread(target=self._guarded, args=(fn,), name=name, daemon=True) for fn, name in workers]
        for t in threads:
            t.start()
        last_status = last_stop = 0.0
        ended = "twin done"
        started = time.monotonic()
        interrupted = False
        try:
            while self.failure is None:
                time.sleep(0.02)
                now = time.monotonic()
                with self.lock:
                    # no frame for the watchdog's timeout: wheels straight and brake, every 50 ms (stale
                    # odometry is judged, and answered with a stop, at each frame by the stack itself)
                    # (in lock-step the sim waits for the twin as well: a late frame is not a stopped camera)
                    lockstep = self._lockstep()
                    watched = not lockstep or self.peers.lost("twin")
                    if watched and self.stack.watchdog.check(now) == "frames" and now - last_stop >= 0.05:
                        last_stop = now
                        self.actuators.write(self.stack.stop(now, self.last_frame_stamp))
                    elif lockstep and now - max(self.stack.watchdog.last_frame or now, last_stop) \
                            >= LockstepClock.RESEND_S:  # waiting on the twin: the answer again, in case it was lost
                        last_stop = now
                        self.actuators.repeat()
                    if now - last_status >= 1.0:
                        last_status = now
                        self._status("running")
                if self.twin_state.get("state") == "done":
                    break
                last_frame = self.stack.watchdog.last_frame
                if self.peers.lost("twin") and now - (last_frame or started) > 2.0:
                    ended = "twin lost"
                    break
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop the car, write the summary, then end
            interrupted, ended = True, "interrupted"
            if self.lock.acquire(timeout=1.0):  # a worker stuck with the lock must not keep the car from ending
                try:
                    self.actuators.write(self.stack.stop(time.monotonic(), self.last_frame_stamp))
                finally:
                    self.lock.release()
        finally:
            self.stopping.set()
            for reader in (self.camera, self.odometry, self.track):
                if reader is not None:
                    reader.wake()
            for t in threads:
                t.join(timeout=5.0)
        if self.failure is not None:
            raise self.failure
        with self.lock:
            out = self._status("done")
        out.update({"ended": ended, "policy": self.cfg.policy, "watchdog": self.stack.watchdog.trips[:20],
                    "drops": self.drops.per_key(), "drop_reasons": dict(self.drops),
                    "kf_updates": self.stack.kf.updates, "kf_skipped": self.stack.kf.skipped, "kf_late": self.stack.kf.late,
                    "kf_restarts": self.stack.kf.restarts,
                    "odometry_waits_timed_out": self.odometry.timeouts, "command_repeats": self.actuators.repeats,
                    "scheduling": self.scheduling,
                    "stage_ms": {k: percentiles(v) for k, v in self.stack.stats.stage_ms.items()},
                    "map_frames": self.stack.map_aid.used_map if self.stack.map_aid else 0,
                    "perception_refused": self.stack.map_aid.refused if self.stack.map_aid else 0,
                    "speed_limited": self.stack.stats.speed_limited,
                    "map_reminders": self.track.reminders if self.track is not None else 0,
                    "routes_without_map": self.routes_without_map,
                    "faults": {"cmd": self.cmd_pub.counts} if self.cmd_pub.spec else {}})
        if self.cfg.summary:
            Path(self.cfg.summary).write_text(json.dumps(out))
        if interrupted:
            raise KeyboardInterrupt
        return out

    def __enter__(self) -> CarNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:

        close_node(self.token, self.session)
