"""What the car's devices deliver and accept: camera frames, T265 pose samples, commands.

The twin's emulated devices (``sim/emulated.py``, over Zenoh in HIL) and the real car's hardware
devices (``real/hardware.py``) produce and consume exactly these, so the car stack cannot tell
them apart. The device interfaces (protocols) are in ``real/devices.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
