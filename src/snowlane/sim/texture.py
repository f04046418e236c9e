"""The top-down road texture of a town: asphalt, edge lines, dashed centre lines, junctions.

Both renderers draw the ground from this one image, so the fast renderer and
PyBullet's agree by construction. Pixel (col, row) covers world
``x = xmin + (col + 0.5) * texel``, ``y = ymax - (row + 0.5) * texel``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from snowlane.sim.geometry import Path
from snowlane.sim.town import Town, load_town

ASPHALT_RGB = (86, 86, 90)
LINE_RGB = (238, 238, 232)
GRASS_RGB = (78, 102, 60)
SNOWFIELD_RGB = (222, 226, 234)
LINE_WIDTH_M = 0.025
"""Width of painted lane lines (m), 1:10 of a 25 cm line."""
DASH_ON_M, DASH_OFF_M = 0.20, 0.20
"""Centre-line dash and gap lengths (m)."""
SHOULDER_M = 0.05
"""Asphalt beyond the edge lines (m)."""


@dataclass(frozen=True)
class TextureFrame:
    """Placement of a texture in the world."""

    xmin: float
    ymax: float
    texel_m: float
    shape: tuple[int, int]
    """(rows, cols)."""

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """World (x, y) -> texture (col, row), float, pixel centres at integers."""
        xy = np.asarray(xy, float)
        return np.stack([(xy[..., 0] - self.xmin) / self.texel_m - 0.5,
                         (self.ymax - xy[..., 1]) / self.texel_m - 0.5], axis=-1)

    def world_from_pixel(self) -> np.ndarray:
        """3x3 homogeneous map texture (col, row, 1) -> world (x, y, 1)."""
        t = self.texel_m
        return np.array([[t, 0, self.xmin + 0.5 * t], [0, -t, self.ymax - 0.5 * t], [0, 0, 1.0]])


def frame_for(town: Town, texel_m: float) -> TextureFrame:
    xmin, ymin, xmax, ymax = town.bounds
    cols = int(np.ceil((xmax - xmin) / texel_m))
    rows = int(np.ceil((ymax - ymin) / texel_m))
    return TextureFrame(xmin, ymax, texel_m, (rows, cols))


_SHIFT = 4  # cv2 fixed-point sub-pixel bits


def _fixed(frame: TextureFrame, path_xy: np.ndarray) -> np.ndarray:
    return np.round(frame.to_pixels(path_xy) * (1 << _SHIFT)).astype(np.int32)


def draw_polyline(img: np.ndarray, frame: TextureFrame, xy: np.ndarray, rgb, width_m: float) -> None:
    """Anti-aliased polyline of world points, ``width_m`` wide."""
    thick = max(1, int(round(width_m / frame.texel_m)))
    cv2.polylines(img, [_fixed(frame, xy)], False, rgb, thick, cv2.LINE_AA, _SHIFT)


def dashes(path: Path, on_m: float, off_m: float) -> list[np.ndarray]:
    """Pieces of ``path`` that carry paint for a dashed line."""
    phase = np.mod(path.s, on_m + off_m) < on_m
    edges = np.flatnonzero(np.diff(phase.astype(np.int8)))
    bounds = np.concatenate([[0], edges + 1, [len(phase)]])
    pts = path.points()
    return [pts[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if phase[a] and b - a >= 2]


def paint_town(town: Town, texel_m: float, winter: bool) -> tuple[np.ndarray, TextureFrame]:
    """The clean road texture of a town (RGB uint8); ``winter`` puts snow beside the road."""
    frame = frame_for(town, texel_m)
    rows, cols = frame.shape
    rng = np.random.default_rng(zlib.crc32(town.name.encode()))
    img = np.empty((rows, cols, 3), np.uint8)
    img[:] = SNOWFIELD_RGB if winter else GRASS_RGB
    noise = rng.normal(0.0, 1.0, (rows // 4 + 1, cols // 4 + 1)).astype(np.float32)
    noise = cv2.resize(noise, (cols, rows), interpolation=cv2.INTER_LINEAR)[..., None]
    w = town.lane_width_m
    half = w + SHOULDER_M
    road_mask = np.zeros((rows, cols), np.uint8)
    for path in town.road_paths:
        left, right = path.offset(half).points(), path.offset(-half).points()
        poly = np.concatenate([left, right[::-1]])
        cv2.fillPoly(road_mask, [_fixed(frame, poly)], 255, cv2.LINE_AA, _SHIFT)
    nodes = np.asarray(town.spec.nodes, float)
    for n in range(len(nodes)):  # junction pads: hull of the arms' end corners
        corners = []
        for k, road in enumerate(town.spec.roads):
            p = town.road_paths[k]
            for end, node in ((0, road.a), (-1, road.b)):
                if node != n:
                    continue
                x, y, th = p.x[end], p.y[end], p.theta[end]
                nx, ny = -np.sin(th), np.cos(th)
                corners += [(x + half * nx, y + half * ny), (x - half * nx, y - half * ny)]
        if len(corners) >= 3:
            hull = cv2.convexHull(_fixed(frame, np.array(corners)))
            cv2.fillConvexPoly(road_mask, hull, 255, cv2.LINE_AA, _SHIFT)
    alpha = (road_mask.astype(np.float32) / 255.0)[..., None]
    asphalt = np.asarray(ASPHALT_RGB, np.float32) + 6.0 * noise
    ground = img.astype(np.float32) + 4.0 * noise
    img = (alpha * asphalt + (1 - alpha) * ground).clip(0, 255).astype(np.uint8)
    for path in town.road_paths:
        for side in (w, -w):
            draw_polyline(img, frame, path.offset(side).points(), LINE_RGB, LINE_WIDTH_M)
        for piece in dashes(path, DASH_ON_M, DASH_OFF_M):
            draw_polyline(img, frame, piece, LINE_RGB, LINE_WIDTH_M)
    return img, frame


@lru_cache(maxsize=8)
def town_texture(name: str, texel_m: float = 0.01, winter: bool = True) -> tuple[np.ndarray, TextureFrame]:
    """Cached clean texture of a named town (treat the array as read-only)."""
    img, frame = paint_town(load_town(name), texel_m, winter)
    img.setflags(write=False)
    return img, frame
