"""The session recorder: an MCAP file of ROS 2 messages, plus a separate ground-truth MCAP.

Why MCAP: it is the ROS 2 default bag format, Foxglove and rerun open it directly, it is
chunked and indexed, and a file whose writer died still reads up to its last complete
chunk. The recorder closes a chunk and flushes it to the OS at least once per wall-clock
second, so a SIGKILL loses at most the last second; the metadata record is written first.

``<name>.mcap`` holds what the car has (camera, odometry, commands, its policy inputs,
rewards it can compute, events). Each record's ``sequence`` is the control step, its ``publish_time``
the car's clock when the message was made or arrived (sim time in HIL), its header stamp the
sensor's own stamp (a T265 sample's, a camera frame's); ``<name>.truth.mcap`` holds the twin's ground truth, in a
file of its own so that a fine-tuning run cannot read it by accident.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer

from snowlane import __version__
from snowlane.logs import messages as m


@dataclass
class StepRecord:
    """What one control step recorded."""

    sim_time_s: float
    step: int
    odom: tuple[float, float, float, float, float, float]
    """Odometry as the car has it: x, y, yaw, vx, vy, yaw rate."""
    cmd_sent: tuple[float, float]
    """[steering, throttle] the policy sent."""
    cmd_applied: tuple[float, float]
    """[steering, throttle] the actuators applied (the twin's truth: it goes to the truth file)."""
    inputs: np.ndarray
    """Policy inputs [d, phi, v, c0..c3] as the car perceived them."""
    reward_terms: dict[str, float] = field(default_factory=dict)
    frame: np.ndarray | None = None
    """RGB uint8 camera frame, or None on steps without one."""
    truth: dict[str, float] | None = None
    """Ground truth (x, y, yaw, vx, vy, yaw_rate, d, phi, c0..c3): goes to the truth file only."""
    t265: list | None = None
    """The T265 samples that reached the car in this period (``T265Pose``), each stamped by the device and
    recorded with its arrival time (``sim_time_s``); None: ``odom`` once (rollouts, which have no T265)."""
    frame_stamp_s: float | None = None
    """The camera frame's stamp as the car had it (None: ``sim_time_s``)."""
    cmd_stamp_s: float | None = None
    """When the command took effect at the servo/ESC input, on the car's clock (None: ``sim_time_s``)."""


class _Mcap:
    def __init__(self, path: Path, chunk_size: int):
        self.f = open(path, "wb")
        self.w = Writer(self.f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.w.start(profile="ros2", library="snowlane")
        self.channels: dict[str, int] = {}

    def channel(self, topic: str) -> int:
        if topic not in self.channels:
            typename = m.TOPIC_TYPES[topic]
            schema = self.w.register_schema(name=typename, encoding="ros2msg", data=m.msgdef(typename).encode())
            self.channels[topic] = self.w.register_channel(topic=topic, message_encoding="cdr", schema_id=schema)
        return self.channels[topic]

    def write(self, topic: str, msg, sim_time_s: float, sequence: int) -> None:
        ch = self.channel(topic)
        self.w.add_message(ch, log_time=time.time_ns(), publish_time=int(round(sim_time_s * 1e9)),
                           data=m.serialize(msg, m.TOPIC_TYPES[topic]), sequence=sequence)

    def close(self) -> None:
        self.w.finish()
        self.f.close()


def truth_path(path: str | Path) -> Path:
    p = Path(path)
    return p.with_name(p.name[:-len(".mcap")] + ".truth.mcap" if p.name.endswith(".mcap") else p.name + ".truth.mcap")


class SessionRecorder:
    """Context manager: ``with SessionRecorder(path, metadata) as rec: rec.start_episode(0); rec.step(...)``."""

    def __init__(self, path: str | Path, metadata: dict, jpeg_quality: int = 85, flush_every_s: float = 1.0,
                 chunk_size: int = 256 * 1024, truth_metadata: dict | None = None):
        """``metadata`` goes into both files; ``truth_metadata`` (e.g. the reality profile) only into the truth file."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.main = _Mcap(self.path, chunk_size)
        self.truth = _Mcap(truth_path(self.path), chunk_size)
        meta = {"schema_version": str(m.SCHEMA_VERSION), "software": _version(),
                **{k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}}
        for rec in (self.main, self.truth):
            rec.w.add_metadata("snowlane", meta)
        if truth_metadata:
            self.truth.w.add_metadata("truth", {k: v if isinstance(v, str) else json.dumps(v)
                                                for k, v in truth_metadata.items()})
        for rec in (self.main, self.truth):
            rec.w.flush()
        self.jpeg = [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)]
        self.flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.episode = -1
        self.steps = 0

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def event(self, kind: str, sim_time_s: float, **data) -> None:
        self.main.write(m.EVENTS, m.text(json.dumps({"kind": kind, "episode": self.episode, "t": sim_time_s, **data})),
                        sim_time_s, self.steps)

    def start_episode(self, sim_time_s: float = 0.0, **info) -> None:
        self.episode += 1
        self.event("episode_start", sim_time_s, **info)

    def end_episode(self, sim_time_s: float, reason: str | None) -> None:
        self.event("episode_end", sim_time_s, reason=reason)
        self._flush()

    def step(self, r: StepRecord) -> None:
        if self.episode < 0:
            raise RuntimeError("call start_episode() before step()")
        t, seq = r.sim_time_s, r.step
        if r.frame is not None:
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(r.frame, cv2.COLOR_RGB2BGR), self.jpeg)
            stamp = t if r.frame_stamp_s is None else r.frame_stamp_s
            self.main.write(m.CAMERA, m.compressed_image(stamp, jpeg.tobytes()), t, seq)
        if r.t265 is None:
            self.main.write(m.ODOM, m.odometry(t, *map(float, r.odom)), t, seq)
        else:  # every sample, stamped by the device; the record's publish time is when it reached the car
            for p in r.t265:
                self.main.write(m.ODOM, m.odometry(p.stamp_s, p.x, p.y, p.yaw, p.vx, p.vy, p.yaw_rate,
                                                   confidence=p.confidence), t, seq)
        cmd_t = t if r.cmd_stamp_s is None else r.cmd_stamp_s
        self.main.write(m.CMD_SENT, m.joy(cmd_t, *map(float, r.cmd_sent)), t, seq)
        self.truth.write(m.CMD_APPLIED, m.joy(cmd_t, *map(float, r.cmd_applied)), t, seq)  # no car can measure it
        self.main.write(m.INPUTS, m.float_array(r.inputs, m.INPUT_LABELS), t, seq)
        if r.reward_terms:
            self.main.write(m.REWARD, m.float_array(list(r.reward_terms.values()), tuple(r.reward_terms)), t, seq)
        if r.truth is not None:
            tr = r.truth
            self.truth.write(m.TRUTH_POSE, m.odometry(t, tr["x"], tr["y"], tr["yaw"], tr["vx"], tr["vy"],
                                                      tr["yaw_rate"], frame="world"), t, seq)
            lane = {k: v for k, v in tr.items() if k not in ("x", "y", "yaw", "vx", "vy", "yaw_rate")}
            self.truth.write(m.TRUTH_LANE, m.float_array(list(lane.values()), tuple(lane)), t, seq)
        self.steps += 1
        if time.monotonic() - self._last_flush >= self.flush_every_s:
            self._flush()

    def _flush(self) -> None:
        self.main.w.flush()
        self.truth.w.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if self.main is not None:
            self.main.close()
            self.truth.close()
            self.main = self.truth = None


def _version() -> str:

    return __version__
