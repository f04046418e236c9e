"""The car's front camera as a pinhole on a mount: what the twin renders with and what the car's
perception projects with (labeller, overlays), so both see the ground through the same model.

The renderers themselves live in ``sim/camera.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraConfig:
    """Front wide-angle camera as mounted on a JetRacer."""

    width: int = 84
    """Image width (px)."""
    height: int = 84
    """Image height (px)."""
    hfov_deg: float = 100.0
    """Horizontal field of view (deg)."""
    mount_height_m: float = 0.14
    """Lens height above the road (m)."""
    mount_forward_m: float = 0.12
    """Lens ahead of the car's reference point (mid-axles) (m)."""
    pitch_deg: float = 22.0
    """Downward tilt (deg)."""
    far_m: float = 12.0
    """Farthest rendered ground distance (m); beyond it is sky/fog."""

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera resolution must be positive, got {self.width}x{self.height}")
        if not 10.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"camera hfov_deg must be in [10, 170], got {self.hfov_deg}")
        if self.mount_height_m <= 0:
            raise ValueError(f"camera mount_height_m must be positive, got {self.mount_height_m}")

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan((self.height / 2.0) / self.fx))

    def intrinsics(self) -> np.ndarray:
        f = self.fx
        return np.array([[f, 0, self.width / 2.0 - 0.5], [0, f, self.height / 2.0 - 0.5], [0, 0, 1.0]])

    def pose(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eye position, forward and up unit vectors in the world for a car pose."""
        p = math.radians(self.pitch_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        eye = np.array([x + self.mount_forward_m * c, y + self.mount_forward_m * s, self.mount_height_m])
        fwd = np.array([math.cos(p) * c, math.cos(p) * s, -math.sin(p)])
        up = np.array([math.sin(p) * c, math.sin(p) * s, math.cos(p)])
        return eye, fwd, up

    def world_to_camera(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (rows: right, down, forward) and eye, OpenCV camera convention."""
        eye, fwd, up = self.pose(x, y, yaw)
        right = np.cross(fwd, up)
        return np.stack([right, -up, fwd]), eye

    def ground_homography(self, x: float, y: float, yaw: float) -> np.ndarray:
        """3x3 map from world ground (X, Y, 1) to image pixels (u, v, 1)."""
        rot, eye = self.world_to_camera(x, y, yaw)
        m = np.stack([rot[:, 0], rot[:, 1], -rot @ eye], axis=1)
        return self.intrinsics() @ m


    def row_ground_depth(self) -> np.ndarray:
        """Optical-axis depth of the ground seen by each image row (m; inf above the horizon)."""
        v = np.arange(self.height, dtype=float)
        p = math.radians(self.pitch_deg)
        drop = math.sin(p) + math.cos(p) * (v - (self.height / 2.0 - 0.5)) / self.fx
        with np.errstate(divide="ignore"):
            depth = np.where(drop > 1e-6, self.mount_height_m / drop, np.inf)
        return depth

    def row_ground_range(self) -> np.ndarray:
        """Horizontal distance to the ground seen by each row's centre pixel (m)."""
        depth = self.row_ground_depth()
        v = np.arange(self.height, dtype=float)
        p = math.radians(self.pitch_deg)
        along = math.cos(p) - math.sin(p) * (v - (self.height / 2.0 - 0.5)) / self.fx
        return depth * along


def project_ground(camera, pose, xy: np.ndarray) -> np.ndarray:
    """Image pixels of ground points ``xy`` (N, 2) seen from car pose ``(x, y, yaw)``; points behind dropped."""
    h = camera.ground_homography(*pose)
    p = np.c_[xy, np.ones(len(xy))] @ h.T
    ok = p[:, 2] > 1e-6
    px = p[ok, :2] / p[ok, 2:3]
    inside = (px[:, 0] > -50) & (px[:, 0] < camera.width + 50) & (px[:, 1] > -50) & (px[:, 1] < camera.height + 50)
    return px[inside]


def cubic_pixels(camera, coef, samples: int = 30) -> np.ndarray:
    """Image pixels of the vehicle-frame centreline cubic ``coef`` (c0..c3) from 0.15 to 1.5 m ahead."""
    xs = np.linspace(0.15, 1.5, samples)
    ys = np.polynomial.polynomial.polyval(xs, np.asarray(coef, np.float64))
    return project_ground(camera, (0.0, 0.0, 0.0), np.c_[xs, ys])
