"""Message codecs for the link: ROS 2 standard types in CDR (rosbags) plus a small attachment.

The payload of every sample is a standard ROS 2 message, so the bytes can be bridged to ROS 2
(rmw_zenoh) and written to MCAP unchanged. The sequence number and send time travel in the
Zenoh attachment, as rmw_zenoh does: ``<QqQII`` = sequence, sender wall time (ns), the sequence
this message answers (commands: the frame), sender compute time (us), episode number. Sim time
is the header stamp. The attachment's last field (``<QqQIIQ``) is the sender: a random number each
node draws at start and also puts in its liveliness token (``alive/<node>/<sender>``), so a
receiver judges order per sender and knows which sender is the peer it talks to.

Decoders return None for a message to drop and count why: ``decode`` (not CDR of the type),
``size`` (wrong image size or array length), ``nonfinite`` (NaN/inf), ``range`` (a command out
of [-1, 1]), ``attachment`` (missing or malformed), ``field`` (a status document field of the wrong
type), ``layout`` (a map the fast decoder cannot read). They never raise on network input, and their
work is bounded by the message size, which each checks first. A :class:`StampGate` drops a frame or T265
sample whose header stamp jumps out of its stream (``stamp``): a finite stamp an hour ahead is as bad as a
NaN to a filter that integrates up to it.
"""

from __future__ import annotations

import json
import math
import struct
from collections import Counter
from dataclasses import dataclass

import numpy as np

from snowlane.logs import messages as m
from snowlane.real.devices import Frame, T265Pose
from snowlane.real.trackmap import TrackMap

ATTACHMENT = struct.Struct("<QqQIIQ")
MAX_SIDE = 2048
IMAGE_T, ODOM_T, CMD_T = "sensor_msgs/msg/Image", "nav_msgs/msg/Odometry", "sensor_msgs/msg/Joy"
CLOCK_T, ARRAY_T, STRING_T = "rosgraph_msgs/msg/Clock", "std_msgs/msg/Float32MultiArray", "std_msgs/msg/String"
PATH_T = "nav_msgs/msg/Path"
MAX_MAP_POINTS = 50_000
"""A route of 1 km at the map's 2 cm spacing (the towns' longest route is ~110 m: 5 300 points)."""
MAX_FRAME_ID = 64
MAX_MAP_BYTES = 4 + 16 + MAX_FRAME_ID + MAX_MAP_POINTS * (56 + 16 + MAX_FRAME_ID)
MAX_STATUS_BYTES = 64 * 1024
NO_REF = 2**64 - 1
# realsense-ros publishes T265 odometry covariance = base * 10^(3 - tracker_confidence)
_COV_BASE = 1e-4


@dataclass(frozen=True)
class Meta:
    seq: int
    wall_ns: int
    ref: int = -1
    compute_us: int = 0
    episode: int = 0
    sender: int = 0


def attachment(seq: int, wall_ns: int, ref: int = -1, compute_us: int = 0, episode: int = 0, sender: int = 0) -> bytes:
    return ATTACHMENT.pack(seq, wall_ns, NO_REF if ref < 0 else ref, max(0, min(int(compute_us), 2**32 - 1)),
                           max(0, min(int(episode), 2**32 - 1)), sender)


def parse_attachment(raw) -> Meta | None:
    if raw is None:
        return None
    b = bytes(raw)
    if len(b) != ATTACHMENT.size:
        return None
    seq, wall, ref, comp, episode, sender = ATTACHMENT.unpack(b)
    return Meta(seq, wall, -1 if ref == NO_REF else ref, comp, episode, sender)


class SequenceGuard:
    """The order of one key's messages, judged per sender. A number at or below the sender's last is
    ``stale``; one more than ``max_jump`` ahead is a ``jump``: dropped. A sender that really skipped ahead
    (an outage longer than ``max_jump`` messages) is followed again once a run continuing the jump has
    lasted ``confirm_s`` with no in-order message in between; while the real stream keeps coming, any
    in-order message (or a lock-step resend of the last one) ends such a run. So messages forged far ahead,
    one or a burst, never make the real stream look stale.

    The mirror case: a number forged far ahead *before* the sender's first genuine message (or a sender
    that restarted its numbering) leaves the real stream below the last accepted number. A run of
    numbers below it that goes on in order (a lock-step resend of the same number counts) for
    ``confirm_below_s`` with nothing at or above the last number in between is followed again. Replayed
    old messages cannot use this while the real stream flows, or waits in lock-step (it resends its last
    frame every 0.5 s, within ``confirm_below_s``). What no guard without authentication can stop is a forger
    who keeps sending in order, in the real sender's name, from before its first message: Zenoh's access
    control and TLS are the tool for that (docs/hil.md)."""

    def __init__(self, max_jump: int, confirm: int = 3, confirm_s: float = 0.5, max_senders: int = 16, clock=None,
                 confirm_below_s: float = 1.0):
        import time

        self.max_jump, self.confirm, self.confirm_s, self.max_senders = max_jump, confirm, confirm_s, max_senders
        self.confirm_below_s = confirm_below_s
        self.clock = clock or time.monotonic
        self.last: dict[int, int] = {}
        self._run: dict[int, tuple[int, int, float]] = {}  # sender -> (last number of a run far ahead, length, start)
        self._below: dict[int, tuple[int, int, float]] = {}  # the same for a run below the last number

    def check(self, sender: int, seq: int) -> str | None:
        """None: accepted (and remembered); otherwise the drop reason."""
        last = self.last.get(sender)
        if last is None:
            if len(self.last) >= self.max_senders:
                return "senders"
            self.last[sender] = seq
            return None
        if seq == last:  # a resend (lock-step) or a replay: the stream at the last number is alive
            self._run.pop(sender, None)
            self._below.pop(sender, None)
            return "stale"
        if seq < last:
            return None if self._confirmed(self._below, sender, seq, self.confirm_below_s) else "stale"
        if seq - last <= self.max_jump:
            self._adopt(sender, seq)
            return None
        return None if self._confirmed(self._run, sender, seq, self.confirm_s) else "jump"

    def _confirmed(self, runs: dict, sender: int, seq: int, confirm_s: float) -> bool:
        """Extend ``sender``'s run in ``runs`` by ``seq``; True (and ``seq`` adopted) once it has lasted."""
        now = self.clock()
        run_last, n, start = runs.get(sender, (None, 0, now))
        if run_last is not None and 0 <= seq - run_last <= self.max_jump:
            n += 1
        else:
            n, start = 1, now
        if n >= self.confirm and now - start >= confirm_s:
            self._adopt(sender, seq)
            return True
        runs[sender] = (seq, n, start)
        return False

    def _adopt(self, sender: int, seq: int) -> None:
        """``seq`` is the sender's last number now; no run, ahead or below, is pending."""
        self.last[sender] = seq
        self._run.pop(sender, None)
        self._below.pop(sender, None)

    def forget(self, sender: int) -> None:
        self.last.pop(sender, None)
        self._run.pop(sender, None)
        self._below.pop(sender, None)


class StampGate:
    """The device time of one key's messages (their header stamps), judged per sender. A stamp more than
    ``max_ahead_s`` after the sender's newest accepted one, or more than ``max_behind_s`` before it, is a
    ``stamp`` drop: a corrupted or forged stamp, which would otherwise send the car's filter integrating to it
    (an hour ahead: 360 000 steps with the lock held) or make every real sample after it look late. A stream
    that really jumped (a device restarted, an outage longer than ``max_ahead_s``) is followed again once a run
    of ``confirm`` messages continuing the jump in order has lasted ``confirm_s`` with no message of the old
    stream in between (as :class:`SequenceGuard` does for numbers: a burst forged at once never re-anchors it).
    A lock-step resend of the refused message counts, so a refused frame is answered after a few resends, not
    never."""

    def __init__(self, max_ahead_s: float, max_behind_s: float, confirm: int = 3, confirm_s: float = 0.5,
                 max_senders: int = 16, clock=None):
        import time

        self.max_ahead_s, self.max_behind_s, self.confirm, self.confirm_s = max_ahead_s, max_behind_s, confirm, confirm_s
        self.max_senders = max_senders
        self.clock = clock or time.monotonic
        self.last: dict[int, float] = {}
        self._run: dict[int, tuple[float, int, float]] = {}  # sender -> (last stamp of the run, length, wall start)

    def check(self, sender: int, stamp: float) -> str | None:
        """None: accepted (the sender's newest stamp moves to it if later); otherwise the drop reason."""
        last = self.last.get(sender)
        if last is None:
            if len(self.last) >= self.max_senders:
                return "senders"
            self.last[sender] = stamp
            return None
        if last - self.max_behind_s <= stamp <= last + self.max_ahead_s:
            self.last[sender] = max(last, stamp)
            self._run.pop(sender, None)
            return None
        now = self.clock()
        run_last, n, start = self._run.get(sender, (None, 0, now))
        if run_last is not None and 0.0 <= stamp - run_last <= self.max_ahead_s:
            n += 1
        else:
            n, start = 1, now
        if n >= self.confirm and now - start >= self.confirm_s:
            self.last[sender] = stamp
            self._run.pop(sender, None)
            return None
        self._run[sender] = (stamp, n, start)
        return "stamp"


class DropCounter(Counter):
    """Counts dropped messages as ``{"<key>:<reason>": n}``."""

    def drop(self, key: str, reason: str) -> None:
        self[f"{key}:{reason}"] += 1

    def per_key(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for k, n in self.items():
            out[k.rsplit(":", 1)[0]] = out.get(k.rsplit(":", 1)[0], 0) + n
        return out


def _parse(data: bytes, typename: str, drops: DropCounter, key: str):
    """The message, or None with a ``decode`` drop counted: any malformed CDR is a drop, never a crash."""
    try:
        return m.deserialize(data, typename)
    except Exception:  # noqa: BLE001
        drops.drop(key, "decode")
        return None


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


# ---------------------------------------------------------------- camera
def encode_image(image: np.ndarray, sim_time_s: float) -> bytes:
    """rgb8 for (H, W, 3), mono8 for (H, W) uint8 images."""
    ts = m.typestore()
    h, w = image.shape[:2]
    ch = 1 if image.ndim == 2 else 3
    msg = ts.types[IMAGE_T](header=m.header(sim_time_s, "camera"), height=h, width=w,
                            encoding="rgb8" if ch == 3 else "mono8", is_bigendian=0, step=w * ch,
                            data=np.ascontiguousarray(image, np.uint8).reshape(-1))
    return m.serialize(msg, IMAGE_T)


def decode_mono(data: bytes, drops: DropCounter, key: str) -> np.ndarray | None:
    """A mono8 Image as (H, W) uint8, or None (dropped and counted)."""
    msg = _parse(data, IMAGE_T, drops, key)
    if msg is None:
        return None
    h, w = int(msg.height), int(msg.width)
    if msg.encoding != "mono8" or not (0 < h <= MAX_SIDE and 0 < w <= MAX_SIDE) or len(msg.data) != h * w:
        drops.drop(key, "size")
        return None
    return np.asarray(msg.data, np.uint8).reshape(h, w)


def decode_image(data: bytes, seq: int, drops: DropCounter, key: str = "camera/image") -> Frame | None:
    msg = _parse(data, IMAGE_T, drops, key)
    if msg is None:
        return None
    h, w = int(msg.height), int(msg.width)
    if (msg.encoding != "rgb8" or not (0 < h <= MAX_SIDE and 0 < w <= MAX_SIDE) or msg.step != w * 3
            or len(msg.data) != h * w * 3):
        drops.drop(key, "size")
        return None
    t = _stamp(msg)
    if not math.isfinite(t):
        drops.drop(key, "nonfinite")
        return None
    return Frame(np.asarray(msg.data, np.uint8).reshape(h, w, 3), t, seq)


# ---------------------------------------------------------------- T265 odometry
def encode_pose(p: T265Pose) -> bytes:
    msg = m.odometry(p.stamp_s, p.x, p.y, p.yaw, p.vx, p.vy, p.yaw_rate)
    cov = _COV_BASE * 10.0 ** (3 - int(p.confidence))
    msg.pose.covariance[[0, 7, 14, 21, 28, 35]] = cov
    msg.twist.covariance[[0, 7, 14, 21, 28, 35]] = cov
    # the twist is world-frame velocity here (as rs2_pose gives it), recorded in the header frame
    return m.serialize(msg, ODOM_T)


def encode_imu(p: T265Pose) -> bytes:
    """sensor_msgs/Imu beside each pose: orientation, angular velocity and the acceleration that
    nav_msgs/Odometry has no field for (realsense-ros also publishes the T265's accel as Imu)."""
    ts = m.typestore()
    g = ts.types
    q = g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(p.yaw / 2), w=math.cos(p.yaw / 2))
    v3 = g["geometry_msgs/msg/Vector3"]
    z9 = np.zeros(9, np.float64)
    msg = g["sensor_msgs/msg/Imu"](header=m.header(p.stamp_s, "odom"), orientation=q, orientation_covariance=z9,
                                   angular_velocity=v3(x=0.0, y=0.0, z=p.yaw_rate), angular_velocity_covariance=z9,
                                   linear_acceleration=v3(x=p.ax, y=p.ay, z=0.0), linear_acceleration_covariance=z9)
    return m.serialize(msg, "sensor_msgs/msg/Imu")


def decode_imu(data: bytes, drops: DropCounter, key: str = "t265/imu") -> tuple[float, float, float] | None:
    """(ax, ay, yaw_rate) or None."""
    msg = _parse(data, "sensor_msgs/msg/Imu", drops, key)
    if msg is None:
        return None
    vals = (msg.linear_acceleration.x, msg.linear_acceleration.y, msg.angular_velocity.z)
    if not all(math.isfinite(v) for v in vals):
        drops.drop(key, "nonfinite")
        return None
    return tuple(float(v) for v in vals)


def decode_pose(data: bytes, seq: int, drops: DropCounter, key: str = "t265/odom") -> T265Pose | None:
    msg = _parse(data, ODOM_T, drops, key)
    if msg is None:
        return None
    x, y, yaw, vx, vy, wz = m.odometry_array(msg)
    t = _stamp(msg)
    cov = float(msg.pose.covariance[0])
    if not all(math.isfinite(v) for v in (x, y, yaw, vx, vy, wz, t, cov)) or cov <= 0:
        drops.drop(key, "nonfinite")
        return None
    confidence = int(round(3 - math.log10(cov / _COV_BASE)))
    return T265Pose(t, float(x), float(y), float(yaw), float(vx), float(vy), float(wz), max(0, min(3, confidence)), seq)


# ---------------------------------------------------------------- commands
def encode_command(servo: float, esc: float, sim_time_s: float) -> bytes:
    return m.serialize(m.joy(sim_time_s, servo, esc), CMD_T)


def decode_command(data: bytes, drops: DropCounter, key: str = "cmd") -> tuple[float, float, float] | None:
    """(servo, esc, sim stamp) or None."""
    msg = _parse(data, CMD_T, drops, key)
    if msg is None:
        return None
    if len(msg.axes) != 2:
        drops.drop(key, "size")
        return None
    servo, esc = float(msg.axes[0]), float(msg.axes[1])
    t = _stamp(msg)
    if not all(math.isfinite(v) for v in (servo, esc, t)):
        drops.drop(key, "nonfinite")
        return None
    if abs(servo) > 1.0 + 1e-6 or abs(esc) > 1.0 + 1e-6:
        drops.drop(key, "range")
        return None
    return servo, esc, t


# ---------------------------------------------------------------- the track map
def encode_map(xy: np.ndarray, junction: np.ndarray, sim_time_s: float) -> bytes:
    """nav_msgs/Path of the route's centreline; position.z = 1 marks points inside a junction."""
    ts = m.typestore()
    g = ts.types
    q = g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    head = m.header(sim_time_s, "map")
    poses = [g["geometry_msgs/msg/PoseStamped"](header=head, pose=g["geometry_msgs/msg/Pose"](
        position=g["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(j)), orientation=q))
        for (x, y), j in zip(xy, junction)]
    return m.serialize(g[PATH_T](header=head, poses=poses), PATH_T)


def _align(n: int, a: int) -> int:
    return (n + a - 1) // a * a


def map_points(data: bytes) -> np.ndarray | str:
    """The (N, 3) positions of a nav_msgs/Path in little-endian CDR whose poses share one frame id (as every
    Path of this link and of a ROS 2 bridge does), read with strided numpy views: O(N) without a Python
    object per pose (50 000 poses in about a millisecond). A string says why it cannot (``size``,
    ``decode``, ``layout``)."""
    if len(data) > MAX_MAP_BYTES:
        return "size"
    body = np.frombuffer(data, np.uint8)
    if len(body) < 28 or bytes(body[:4]) != b"\x00\x01\x00\x00":
        return "decode"
    b = body[4:]
    u32 = lambda off: int(np.frombuffer(b, "<u4", 1, off)[0])  # noqa: E731
    top_id = u32(8)
    if not 1 <= top_id <= MAX_FRAME_ID or 12 + top_id + 4 > len(b):
        return "decode"
    count_at = _align(12 + top_id, 4)
    if count_at + 4 > len(b):
        return "decode"
    n = u32(count_at)
    if not 2 <= n <= MAX_MAP_POINTS:
        return "size"
    h0 = count_at + 4
    if h0 + 12 > len(b):
        return "decode"
    frame_id = u32(h0 + 8)
    if not 1 <= frame_id <= MAX_FRAME_ID:
        return "layout"
    head = _align(12 + frame_id, 8)
    pos0, stride = _align(h0 + 12 + frame_id, 8), head + 56
    if len(b) != pos0 + (n - 1) * stride + 56:
        return "layout"
    ids = np.ndarray((n - 1,), "<u4", buffer=b, offset=pos0 + stride - head + 8, strides=(stride,)) if n > 1 else ()
    if np.any(np.asarray(ids) != frame_id):
        return "layout"
    return np.array(np.ndarray((n, 3), "<f8", buffer=b, offset=pos0, strides=(stride, 8)))


def decode_map(data: bytes, drops: DropCounter, key: str = "map"):
    """A :class:`~snowlane.real.trackmap.TrackMap`, or None (dropped and counted). The size is checked before
    anything is read, and the read is :func:`map_points`, so the work per message is bounded."""
    pts = map_points(bytes(data))
    if isinstance(pts, str):
        drops.drop(key, pts)
        return None
    if not np.all(np.isfinite(pts)) or np.abs(pts).max() > 1e6:
        drops.drop(key, "nonfinite")
        return None
    return TrackMap(pts[:, :2], pts[:, 2] > 0.5)


# ---------------------------------------------------------------- small things
def encode_clock(sim_time_s: float) -> bytes:
    ts = m.typestore()
    sec, nanosec = divmod(int(round(sim_time_s * 1e9)), 1_000_000_000)
    return m.serialize(ts.types[CLOCK_T](clock=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)),
                       CLOCK_T)


def decode_clock(data: bytes, drops: DropCounter, key: str = "clock") -> float | None:
    msg = _parse(data, CLOCK_T, drops, key)
    if msg is None:
        return None
    return msg.clock.sec + msg.clock.nanosec * 1e-9


def encode_array(values, labels: tuple[str, ...]) -> bytes:
    return m.serialize(m.float_array(values, labels), ARRAY_T)


def decode_array(data: bytes, labels: tuple[str, ...], drops: DropCounter, key: str) -> np.ndarray | None:
    msg = _parse(data, ARRAY_T, drops, key)
    if msg is None:
        return None
    if tuple(m.labels_of(msg)) != tuple(labels) or len(msg.data) != len(labels):
        drops.drop(key, "size")
        return None
    arr = np.asarray(msg.data, np.float64)
    if not np.all(np.isfinite(arr)):
        drops.drop(key, "nonfinite")
        return None
    return arr


def encode_status(status: dict) -> bytes:
    return m.serialize(m.text(json.dumps(status)), STRING_T)


STATUS_FIELDS: dict[str, type | tuple] = {
    "node": str, "state": str, "clock": str, "policy": str, "engine": str, "policy_sha256": str, "inputs": str,
    "desnow": bool, "watchdog": (str, type(None)),
    "frames": int, "skipped_stale": int, "watchdog_trips": int, "episode": int, "departure": int, "collision": int,
    "stall": int, "goal": int, "t": float, "v": float, "d": float, "car_alive": bool, "failsafe": bool,
    "drops": "counts", "compute_ms": "numbers", "latency_ms": "numbers"}
"""The fields a node's status document may carry and their types; other fields are ignored."""
_MAX_STR, _MAX_ENTRIES, _MAX_COUNT = 256, 256, 2**53


def _valid_field(kind, v) -> bool:
    if kind is type(None):
        return v is None
    if kind is int:
        return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= _MAX_COUNT
    if kind is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if kind is bool:
        return isinstance(v, bool)
    if kind is str:
        return isinstance(v, str) and len(v) <= _MAX_STR
    if isinstance(kind, tuple):
        return any(_valid_field(k, v) for k in kind)
    if not isinstance(v, dict) or len(v) > _MAX_ENTRIES or not all(isinstance(k, str) and len(k) <= _MAX_STR for k in v):
        return False
    if kind == "counts":
        return all(_valid_field(int, x) for x in v.values())
    return all(x is None or _valid_field(float, x) for x in v.values())  # "numbers": percentiles, None when empty


def decode_status(data: bytes, drops: DropCounter, key: str = "status") -> dict | None:
    """A node's status document with only the fields of :data:`STATUS_FIELDS`, each of its type (counts are
    non-negative integers, numbers finite, strings short); None (dropped and counted) otherwise."""
    if len(data) > MAX_STATUS_BYTES:
        drops.drop(key, "size")
        return None
    try:
        out = json.loads(m.deserialize(data, STRING_T).data)
    except Exception:  # noqa: BLE001  (json rejects NaN only when asked: parse_constant below would too)
        drops.drop(key, "decode")
        return None
    if not isinstance(out, dict):
        drops.drop(key, "decode")
        return None
    clean = {}
    for name, kind in STATUS_FIELDS.items():
        if name in out:
            if not _valid_field(kind, out[name]):
                drops.drop(key, "field")
                return None
            clean[name] = out[name]
    return clean
