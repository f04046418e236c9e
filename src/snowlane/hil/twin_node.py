"""``snowlane hil twin``: the twin (:class:`~snowlane.hil.twin.TwinCore`) on Zenoh.

Each control period: publish the period's T265 samples, the clock and the camera frame; wait for
the car's answer through the clock (:mod:`snowlane.hil.clock`); step the twin with it; record,
republish the map on a new route, show a status line once a second; end when the duration is
reached or the car is gone. The truth never goes on the network: only into the recording.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from snowlane.hil import codec
from snowlane.hil.clock import CLOCKS, CommandInbox, make_clock
from snowlane.hil.faults import FaultyPublisher
from snowlane.hil.keys import Keys
from snowlane.hil.link import Peers, close_node, declare_node, guarded_subscriber, new_sender, open_session
from snowlane.hil.sched import check_positive, check_priority, realtime
from snowlane.hil.stats import percentiles, quiet_gc
from snowlane.hil.twin import TwinConfig, TwinCore
from snowlane.hil.twin_recording import CarView, TwinRecording, session_metadata
from snowlane.logs.messages import INPUT_LABELS


@dataclass(frozen=True)
class TwinNodeConfig:
    """Arguments of ``snowlane hil twin``."""

    car_id: str = "jetracer"
    clock: str = "lockstep"
    """'lockstep' (advance only when the command for the frame arrived) or 'realtime' (wall-clock rate)."""
    lockstep_timeout_s: float = 1.0
    """Lock-step: wall seconds the car may be gone (no liveliness token) before the twin steps without its command
    (the failsafe then acts); while the car is alive the twin waits for it however slow it is."""
    start_timeout_s: float = 120.0
    """Wall seconds to wait for the car to come alive."""
    car_lost_s: float = 3.0
    """End the session when the car has been gone this long (wall s) and the car stands still."""
    record: str = ""
    """Folder to record the session into (session.mcap + session.truth.mcap, and session.rrd)."""
    rrd: bool = True
    """With --record: also write session.rrd (rerun's view of the session, ~40 % of a recording's cost; without
    it 'snowlane review' converts session.mcap on the fly)."""
    summary: str = ""
    """Write the twin's summary JSON here."""
    started_file: str = ""
    """Create this file when the twin starts stepping (``hil session`` times ``--kill`` from it)."""
    progress: bool = True
    """Print a status line every second to stderr."""
    rt_priority: int = 10
    """SCHED_FIFO priority of Zenoh's threads (0: normal scheduling; physics and rendering always run
    on the normal scheduler); falls back to normal scheduling where the kernel refuses (see snowlane.hil.sched)."""

    def validate(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        check_positive(self, ("lockstep_timeout_s", "start_timeout_s", "car_lost_s"))
        check_priority(self.rt_priority)


def status_line(s: dict, core: TwinCore, drops: int) -> str:
    """The once-a-second console line of a running twin."""
    lat = s["latency_ms"]["p50"]
    return (f"t {core.t:6.1f} s  v {s['v']:4.2f} m/s  d {s['d']:+.3f} m  episode {core.episode}  "
            f"departures {core.events['departure']}  latency p50 {'-' if lat is None else f'{lat:.1f} ms'}  "
            f"drops {drops}  car {'alive' if s['car_alive'] else 'LOST'}{'  FAILSAFE' if core.failsafe else ''}")


class TwinNode:
    """A context manager: ``with TwinNode(...) as node: summary = node.run()``."""

    def __init__(self, twin: TwinConfig, node: TwinNodeConfig, link, faults=()):
        node.validate()
        self.cfg, self.node = twin, node
        self.keys = k = Keys(node.car_id)
        self.drops = codec.DropCounter()
        self.core = TwinCore(twin)
        self.session = open_session(link, "twin")
        self.sender = new_sender()
        self.token = declare_node(self.session, k, "twin", self.sender)
        self.peers = Peers(self.session, k.all_alive)
        from_car = self.peers.sends("car")
        keys = {"camera": k.camera, "odom": k.odom, "clock": k.clock, "status": k.status("twin"), "map": k.map,
                "imu": k.imu}
        spec = {f.key: f for f in faults}
        unknown = set(spec) - {k.name(key) for key in keys.values()}
        if unknown:
            raise ValueError(f"twin publishes no key {sorted(unknown)}; faults on the car's keys go to 'hil car'")
        big = dict(congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        # fault seeds as numbered before the unused 'truth' key went (fault draws unchanged)
        seeds = {"camera": 10, "odom": 11, "clock": 12, "status": 14, "map": 15, "imu": 16}
        self.pubs = {name: FaultyPublisher(self.session.declare_publisher(key, **big), spec.get(k.name(key)),
                                           seed=twin.seed + seeds[name])
                     for name, key in keys.items()}
        self.inbox = CommandInbox()
        self.car = CarView()
        subs = [(k.cmd, "cmd", self._on_cmd), (k.inputs, "policy/inputs", self._on_inputs),
                (k.status("car"), "status/car", self._on_car_status)]
        if node.record:  # what the car saw, for the recording only
            subs += [(k.desnowed, "debug/desnowed", self._on_desnowed), (k.attention, "debug/attention", self._on_attention)]
        self.subs = [guarded_subscriber(self.session, key, self.drops, name, fn, accept=from_car) for key, name, fn in subs]
        self.recording: TwinRecording | None = None
        self.frame_seq = 0
        self.pose_seq = 0
        self._map_payload = None
        self.map_sent = 0.0
        self._last: list = []
        """The frame last sent and the T265 sample before it, as (publisher key, payload, attachment): what a lock-step
        resend repeats."""
        self.clock = None
        self.scheduling: dict = {}

    # ------------------------------------------------------------ callbacks (guarded: see link.guarded_subscriber)
    def _on_cmd(self, sample, meta) -> None:
        now = time.time_ns()
        got = codec.decode_command(bytes(sample.payload), self.drops)
        if got is None:
            return
        refused = self.inbox.offer(meta.ref, meta.compute_us, got[:2], now)
        if refused and refused != "duplicate":
            self.drops.drop("cmd", refused)

    def _on_inputs(self, sample, meta) -> None:
        arr = codec.decode_array(bytes(sample.payload), INPUT_LABELS, self.drops, "policy/inputs")
        if arr is not None:
            self.car.inputs = arr.astype(np.float32)

    def _on_car_status(self, sample, meta) -> None:
        st = codec.decode_status(bytes(sample.payload), self.drops, "status/car")
        if st is not None:
            self.car.status = st

    def _on_desnowed(self, sample, meta) -> None:
        f = codec.decode_image(bytes(sample.payload), 0, self.drops, "debug/desnowed")
        if f is not None:
            self.car.desnowed = f.image

    def _on_attention(self, sample, meta) -> None:
        a = codec.decode_mono(bytes(sample.payload), self.drops, "debug/attention")
        if a is not None:
            self.car.attention = a

    # ------------------------------------------------------------ publishing
    def _publish(self) -> int | None:
        """The period's T265 samples, the clock and the camera frame; returns the frame's sequence number
        (None when the camera dropped the frame: nothing to answer)."""
        core = self.core
        wall = time.time_ns()
        split = core.episode_split if core.episode_split is not None else 0
        self._last = []
        for i, p in enumerate(core.poses):  # the old episode's last samples keep its number (the car resets after them)
            self.pose_seq += 1
            att = codec.attachment(self.pose_seq, wall, episode=core.episode - 1 if i < split else core.episode,
                                   sender=self.sender)
            odom, imu = codec.encode_pose(p), codec.encode_imu(p)
            self.pubs["odom"].put(odom, att, core.t)
            self.pubs["imu"].put(imu, att, core.t)
            self._last = [("odom", odom, att), ("imu", imu, att)]  # the frame's ref: what a resend repeats
        self.pubs["clock"].put(codec.encode_clock(core.t), codec.attachment(core.steps, wall, sender=self.sender), core.t)
        self.frame_img, stamp = core.frame(), core.frame_stamp()
        self.frame_stamp = stamp
        self.true_coef = core.env.coefficients()
        if self.frame_img is None:
            return None
        payload = codec.encode_image(self.frame_img, stamp)
        seq = self.frame_seq
        sent = self.inbox.sent(seq)
        # ref = the last T265 sample sent before this frame, so the car can wait for it
        att = codec.attachment(seq, sent, ref=self.pose_seq, episode=core.episode, sender=self.sender)
        self.pubs["camera"].put(payload, att, core.t)
        self._last.append(("camera", payload, att))
        self.frame_seq += 1
        return seq

    def _resend(self) -> None:
        """The frame waited on again, after the period's last T265 sample and the route's map (lock-step: the same
        bytes, so a copy lost or corrupted on the way is made good and the car drops any it already has)."""
        core = self.core
        if self._map_payload is not None and self._map_payload[0] == core.episode:
            self._publish_map()
        for key, payload, att in self._last:
            self.pubs[key].put(payload, att, core.t)

    def _publish_map(self) -> None:
        """This route's map; encoded once per route, the 2 s reminders resend the same bytes."""
        core = self.core
        if self._map_payload is None or self._map_payload[0] != core.episode:
            self._map_payload = (core.episode, codec.encode_map(*core.track_map(), core.t))
        self.pubs["map"].put(self._map_payload[1], codec.attachment(core.episode, time.time_ns(), episode=core.episode,
                                                                              sender=self.sender),
                             core.t)
        self.map_sent = time.monotonic()

    def _status(self, state: str) -> dict:
        core = self.core
        out = {"node": "twin", "state": state, "t": core.t, "v": core.env.state.vx,
               "d": core.lateral[-1] if core.lateral else 0.0, "episode": core.episode, **core.events,
               "latency_ms": percentiles(self.inbox.latency_ms[-300:]), "drops": dict(self.drops),
               "car_alive": self.peers.is_alive("car"), "failsafe": core.failsafe, "clock": self.node.clock}
        self.pubs["status"].put(codec.encode_status(out), codec.attachment(core.steps, time.time_ns(), sender=self.sender), core.t)
        return out

    # ------------------------------------------------------------ the loop
    def run(self) -> dict:
        self._wait_for_car()
        if self.node.record:
            seen, truth = session_metadata(self.core, dataclasses.asdict(self.node))
            self.recording = TwinRecording(self.node.record, seen, self.core, truth, rrd=self.node.rrd)
        quiet_gc()
        self.scheduling = realtime(self.node.rt_priority)
        time.sleep(0.2)  # let the car's subscriptions settle
        self._publish_map()
        clock = self.clock = make_clock(self.node.clock, self.node.lockstep_timeout_s,
                                        lambda: self.peers.is_alive("car"), self._resend)
        if self.node.started_file:
            Path(self.node.started_file).touch()
        start, last_status, lost_since, ended = time.monotonic(), 0.0, None, "duration"
        try:
            while self.core.t < self.cfg.duration_s - 1e-9:
                seq = self._publish()
                cmd = None if seq is None else clock.wait(self.inbox, seq, self.core.steps, self.core.dt)
                self._step(cmd)
                now = time.monotonic()
                if now - last_status >= 1.0:
                    last_status = now
                    self._show(self._status("running"))
                lost_since = (lost_since or now) if self.peers.lost("car") else None
                if lost_since is not None and now - lost_since > self.node.car_lost_s \
                        and abs(self.core.env.state.vx) < 0.05:
                    ended = "car lost"
                    break
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM (the CLI turns it into this): keep what was recorded
            self._finish("interrupted", clock.timeouts, time.monotonic() - start)
            raise
        return self._finish(ended, clock.timeouts, time.monotonic() - start)

    def _wait_for_car(self) -> None:
        t0 = time.monotonic()
        while not self.peers.is_alive("car"):
            if time.monotonic() - t0 > self.node.start_timeout_s:
                raise RuntimeError(f"no car stack came alive on {self.keys.alive('car')} within "
                                   f"{self.node.start_timeout_s:.0f} s")
            time.sleep(0.02)

    def _step(self, cmd) -> None:
        """One period with ``cmd``; then record it and follow a new route."""
        core = self.core
        episode, failsafe_before = core.episode, len(core.failsafe_trips)
        truth = core.step(cmd)
        if self.recording is not None:
            latency = self.inbox.latency_ms[-1] if self.inbox.latency_ms else None
            self.recording.step(truth, self.frame_img, self.true_coef, self.car, latency, self.frame_stamp)
            self.recording.events(failsafe_before, self.car.status, self.drops)
        if core.episode != episode or time.monotonic() - self.map_sent > 2.0:
            self._publish_map()  # a new route, or a reminder for a car that came late
        if core.episode != episode and self.recording is not None:
            self.recording.new_episode(truth["event"])

    def _show(self, status: dict) -> None:
        if self.node.progress:
            print(status_line(status, self.core, sum(self.drops.values())), file=sys.stderr, flush=True)

    def _finish(self, ended: str, lockstep_timeouts: int, wall_s: float) -> dict:
        out = self.core.summary()
        out.update({"ended": ended, "clock": self.node.clock, "wall_s": wall_s, "lockstep_timeouts": lockstep_timeouts,
                    "lockstep_resends": getattr(self.clock, "resends", 0), "command_duplicates": self.inbox.duplicates,
                    "realtime_slips": getattr(self.clock, "slips", 0),
                    "realtime_slipped_s": round(getattr(self.clock, "slipped_s", 0.0), 4),
                    "realtime_max_late_ms": round(getattr(self.clock, "max_late_s", 0.0) * 1e3, 2),
                    "realtime_slip_log": getattr(self.clock, "log", []),
                    "latency_ms": percentiles(self.inbox.latency_ms), "transport_ms": percentiles(self.inbox.transport_ms),
                    "commands": len(self.inbox.latency_ms), "frames": self.frame_seq, "scheduling": self.scheduling,
                    "drops": self.drops.per_key(), "drop_reasons": dict(self.drops),
                    "faults": {n: p.counts for n, p in self.pubs.items() if p.spec is not None}})
        for _ in range(3):
            self._status("done")
            time.sleep(0.05)
        if self.recording is not None:
            out.update(self.recording.close(ended))
        if self.node.summary:
            Path(self.node.summary).write_text(json.dumps(out))
        return out

    def __enter__(self) -> TwinNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        close_node(self.token, self.session)
        self.core.close()
