"""Key expressions under ``snowlane/<car_id>/...`` and the message type on each."""

from __future__ import annotations

import re
from dataclasses import dataclass

CAR_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


@dataclass(frozen=True)
class Keys:
    car_id: str = "jetracer"

    def __post_init__(self):
        if not CAR_ID.match(self.car_id):
            raise ValueError(f"car id must be 1-64 letters, digits, '_' or '-', got {self.car_id!r}")

    def _k(self, suffix: str) -> str:
        return f"snowlane/{self.car_id}/{suffix}"

    @property
    def camera(self) -> str:
        """sensor_msgs/msg/Image (rgb8), twin -> car."""
        return self._k("camera/image")

    @property
    def odom(self) -> str:
        """nav_msgs/msg/Odometry (the emulated T265 at 200 Hz), twin -> car."""
        return self._k("t265/odom")

    @property
    def imu(self) -> str:
        """sensor_msgs/msg/Imu with the T265's acceleration, one per odometry sample, twin -> car."""
        return self._k("t265/imu")

    @property
    def cmd(self) -> str:
        """sensor_msgs/msg/Joy, axes = [servo, esc] channel values, car -> twin."""
        return self._k("cmd")

    @property
    def inputs(self) -> str:
        """std_msgs/msg/Float32MultiArray [d, phi, v, c0..c3] as the car perceived them, car -> recorder."""
        return self._k("policy/inputs")

    @property
    def map(self) -> str:
        """nav_msgs/msg/Path the known track map: the route's centreline, z = 1 inside junctions, twin -> car."""
        return self._k("map")

    @property
    def desnowed(self) -> str:
        """sensor_msgs/msg/Image (rgb8) the desnowed frame the DCNN saw, car -> recorder (only when recording)."""
        return self._k("debug/desnowed")

    @property
    def attention(self) -> str:
        """sensor_msgs/msg/Image (mono8) AR-CADPG's spatial attention map, car -> recorder (only when recording)."""
        return self._k("debug/attention")

    @property
    def clock(self) -> str:
        """rosgraph_msgs/msg/Clock, the twin's sim time."""
        return self._k("clock")

    def status(self, node: str) -> str:
        """std_msgs/msg/String JSON status of a node, 1 Hz and at exit."""
        return self._k(f"status/{node}")

    def alive(self, node: str, sender: int | None = None) -> str:
        """Liveliness token of a node run: ``alive/<node>/<sender>``, the sender number (16 hex digits) its
        messages carry in their attachment; without ``sender``, every run of that node."""
        return self._k(f"alive/{node}/" + ("*" if sender is None else f"{sender:016x}"))

    @property
    def all_status(self) -> str:
        return self._k("status/*")

    @property
    def all_alive(self) -> str:
        return self._k("alive/**")

    def name(self, key: str) -> str:
        """Short name of a key for drop counters ('camera/image' for snowlane/<car>/camera/image)."""
        prefix = f"snowlane/{self.car_id}/"
        return key[len(prefix):] if key.startswith(prefix) else key
