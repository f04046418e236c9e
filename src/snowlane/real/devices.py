"""The car's devices behind one small interface: camera, odometry, actuators.

Two families implement it: emulated devices fed by the twin over Zenoh (:mod:`snowlane.hil.car`)
and hardware devices for a real JetRacer (:mod:`snowlane.real.hardware`). The stack only ever
sees these types, so it cannot reach the twin's ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Frame:
    image: np.ndarray
    """RGB uint8 (H, W, 3)."""
    stamp_s: float
    """Capture time (s, the device clock: sim time in HIL)."""
    seq: int
    """Frame number from the camera."""


@dataclass(frozen=True)
class T265Pose:
    """The fields of librealsense's ``rs2_pose`` the stack uses, in a planar world frame (x, y, yaw).

    The T265's own frame (+X right, +Y up, +Z back) is converted by the device adapter.
    """

    stamp_s: float
    x: float
    y: float
    yaw: float
    vx: float
    """World-frame velocity (m/s)."""
    vy: float
    yaw_rate: float
    """rad/s."""
    confidence: int
    """tracker_confidence: 0 failed, 1 low, 2 medium, 3 high."""
    seq: int = 0
    ax: float = 0.0
    """World-frame acceleration (m/s^2; rs2_pose.acceleration)."""
    ay: float = 0.0


@dataclass(frozen=True)
class Command:
    steering: float
    """JetRacer steering in [-1, 1] (before gain and offset)."""
    throttle: float
    """JetRacer throttle in [-1, 1] (before gain)."""
    stamp_s: float = 0.0
    frame_seq: int = -1
    """The frame this command answers (-1: none, e.g. a watchdog stop)."""
    info: dict = field(default_factory=dict)


class Camera(Protocol):
    """A polled camera (the hardware's :class:`~snowlane.real.hardware.CSICameraDevice`). The HIL car's
    :class:`~snowlane.hil.car.ZenohCamera` pushes frames instead: its frame thread blocks in ``recv`` and
    gets each newest frame as it comes, so it has no ``latest``. Either way the stack skips a frame
    whose ``seq`` it has already handled."""

    def latest(self) -> Frame | None:
        """The newest frame (never an older buffered one), or None if none has arrived."""


class Odometry(Protocol):
    def drain(self) -> list[T265Pose]:
        """Every pose sample that arrived since the last call, oldest first."""


class Actuators(Protocol):
    def write(self, cmd: Command) -> None:
        """Send steering and throttle (JetRacer units, calibration applied by the device)."""
