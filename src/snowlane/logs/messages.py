"""ROS 2 standard messages in CDR (via the pure-Python ``rosbags``): the recording and link vocabulary.

Every message carries sim time in its header stamp; the MCAP record adds the wall time
(``log_time``) and the step number (``sequence``). Standard types only:

| topic | type | content |
| --- | --- | --- |
| ``/camera/image/compressed`` | sensor_msgs/msg/CompressedImage | JPEG camera frame |
| ``/t265/odom`` | nav_msgs/msg/Odometry | odometry as the car sees it (pose, twist) |
| ``/cmd/sent`` | sensor_msgs/msg/Joy | axes = [steering, throttle] in [-1, 1] |
| ``/policy/inputs`` | std_msgs/msg/Float32MultiArray | [d, phi, v, c0, c1, c2, c3] as perceived |
| ``/reward`` | std_msgs/msg/Float32MultiArray | reward terms computable on the car, labelled |
| ``/events`` | std_msgs/msg/String | JSON: episode starts/ends, departures, watchdog, drops |
| ``/truth/...``, ``/cmd/applied`` | (separate ``.truth.mcap`` file) | the truth and the executed commands, never read by transfer |
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from rosbags.typesys import Stores, get_typestore

from snowlane.contract.observation import STATE_NAMES

SCHEMA_VERSION = 2
"""2: ``/cmd/applied`` moved to the truth file (a real car cannot measure what its servo did)."""
CAMERA, ODOM, CMD_SENT, CMD_APPLIED = "/camera/image/compressed", "/t265/odom", "/cmd/sent", "/cmd/applied"
INPUTS, REWARD, EVENTS = "/policy/inputs", "/reward", "/events"
TRUTH_POSE, TRUTH_LANE = "/truth/pose", "/truth/lane"
TOPIC_TYPES = {
    CAMERA: "sensor_msgs/msg/CompressedImage", ODOM: "nav_msgs/msg/Odometry",
    CMD_SENT: "sensor_msgs/msg/Joy", CMD_APPLIED: "sensor_msgs/msg/Joy",
    INPUTS: "std_msgs/msg/Float32MultiArray", REWARD: "std_msgs/msg/Float32MultiArray",
    EVENTS: "std_msgs/msg/String",
    TRUTH_POSE: "nav_msgs/msg/Odometry", TRUTH_LANE: "std_msgs/msg/Float32MultiArray",
}
INPUT_LABELS = STATE_NAMES
"""Labels of ``/policy/inputs``: the contract's state vector."""


@lru_cache(maxsize=1)
def typestore():
    return get_typestore(Stores.ROS2_HUMBLE)


def msgdef(typename: str) -> str:
    """The ros2msg schema text (with dependencies) that MCAP readers such as Foxglove expect."""
    return typestore().generate_msgdef(typename)[0]


def _t(name: str):
    return typestore().types[name]


def header(sim_time_s: float, frame: str):
    ts = typestore()
    sec, nanosec = divmod(int(round(sim_time_s * 1e9)), 1_000_000_000)
    stamp = ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    return ts.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def stamp_seconds(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def serialize(msg, typename: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, typename))


def deserialize(data: bytes, typename: str):
    return typestore().deserialize_cdr(data, typename)


def compressed_image(sim_time_s: float, jpeg: bytes):
    return _t("sensor_msgs/msg/CompressedImage")(header=header(sim_time_s, "camera"), format="jpeg",
                                                 data=np.frombuffer(jpeg, np.uint8))


def joy(sim_time_s: float, steering: float, throttle: float):
    return _t("sensor_msgs/msg/Joy")(header=header(sim_time_s, "base_link"),
                                     axes=np.array([steering, throttle], np.float32), buttons=np.zeros(0, np.int32))


def float_array(values, labels: tuple[str, ...]):
    ts = typestore()
    dims = [ts.types["std_msgs/msg/MultiArrayDimension"](label=lab, size=1, stride=1) for lab in labels]
    layout = ts.types["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0)
    return ts.types["std_msgs/msg/Float32MultiArray"](layout=layout, data=np.asarray(values, np.float32))


def labels_of(msg) -> list[str]:
    return [d.label for d in msg.layout.dim]


def text(s: str):
    return _t("std_msgs/msg/String")(data=s)


CONFIDENCE_BASE_COV = 1e-6
"""Tracker confidence rides in the pose covariance as realsense-ros encodes it: diagonal = base * 10^(3 - confidence)."""


def odometry(sim_time_s: float, x: float, y: float, yaw: float, vx: float, vy: float, yaw_rate: float,
             frame: str = "odom", confidence: int | None = None):
    """Planar odometry: position, yaw quaternion, body-frame twist (and the T265's tracker confidence, 0-3)."""
    ts = typestore()
    g = ts.types
    q = g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    pose = g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=q)
    cov = np.zeros(36, np.float64)
    if confidence is not None:
        cov[::7] = CONFIDENCE_BASE_COV * 10.0 ** (3 - int(confidence))
    twist = g["geometry_msgs/msg/Twist"](linear=g["geometry_msgs/msg/Vector3"](x=vx, y=vy, z=0.0),
                                         angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=yaw_rate))
    return g["nav_msgs/msg/Odometry"](
        header=header(sim_time_s, frame), child_frame_id="base_link",
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov.copy()))


def odometry_array(msg) -> np.ndarray:
    """[x, y, yaw, vx, vy, yaw_rate] of an Odometry message."""
    p, q, t = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    return np.array([p.x, p.y, yaw, t.linear.x, t.linear.y, t.angular.z])


def confidence_of(msg) -> int:
    """The tracker confidence of an :func:`odometry` message (3 when none was recorded)."""
    c = float(msg.pose.covariance[0])
    return 3 if c <= 0 else int(min(max(round(3 - math.log10(c / CONFIDENCE_BASE_COV)), 0), 3))
