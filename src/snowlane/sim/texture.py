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


MAT_RGB = (172, 166, 104)
"""Straw colour of a tatami mat."""
MAT_BORDER_RGB = (40, 52, 44)
"""The cloth border (heri) along a mat's long sides."""
MAT_M = (1.8, 0.9)
"""A tatami mat, long side by short side (m): the paper's track is real mats under a 1:10 car."""


@dataclass(frozen=True)
class Surface:
    """What the ground is made of (a reality profile's track; defaults: the twin's asphalt towns)."""

    kind: str = "asphalt"
    """'asphalt' (roads on grass or snow fields) or 'tatami' (mats everywhere, lanes in tape)."""
    line_rgb: tuple[int, int, int] = LINE_RGB
    line_width_m: float = LINE_WIDTH_M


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


def paint_tatami(frame: TextureFrame, rng: np.random.Generator) -> np.ndarray:
    """Tatami mats in a brick layout: straw weave along each mat, dark seams, cloth borders."""
    rows, cols = frame.shape
    t = frame.texel_m
    long_px, short_px = int(round(MAT_M[0] / t)), int(round(MAT_M[1] / t))
    r, c = np.mgrid[0:rows, 0:cols]
    band = r // short_px  # mats lie in rows of short-side height, each row shifted by half a mat
    along = (c + (band % 2) * (long_px // 2)) % long_px
    across = r % short_px
    shade = rng.normal(0.0, 7.0, (int(band.max()) + 1, cols // long_px + 2))  # each mat a little different
    mat_id = (c + (band % 2) * (long_px // 2)) // long_px
    weave = np.where((along // 1) % 2 == 0, 4.0, -4.0)  # straw stripes across the mat's long axis
    noise = cv2.resize(rng.normal(0.0, 1.0, (rows // 3 + 1, cols // 3 + 1)).astype(np.float32), (cols, rows))
    base = np.asarray(MAT_RGB, np.float32) + (shade[band, mat_id] + weave + 5.0 * noise)[..., None]
    border = max(1, int(round(0.03 / t)))
    cloth = (across < border) | (across >= short_px - border)
    seam = (along == 0) | (across == 0)
    img = base.clip(0, 255).astype(np.uint8)
    img[cloth] = MAT_BORDER_RGB
    img[seam] = (60, 56, 40)
    return img


def paint_town(town: Town, texel_m: float, winter: bool, surface: Surface = Surface()) -> tuple[np.ndarray, TextureFrame]:
    """The clean road texture of a town (RGB uint8); ``winter`` puts snow beside the road."""
    frame = frame_for(town, texel_m)
    if surface.kind == "tatami":
        return _paint_lines(paint_tatami(frame, np.random.default_rng(zlib.crc32(town.name.encode()))), frame, town,
                            surface), frame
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
    return _paint_lines(img, frame, town, surface), frame


def _paint_lines(img: np.ndarray, frame: TextureFrame, town: Town, surface: Surface) -> np.ndarray:
    w = town.lane_width_m
    for path in town.road_paths:
        for side in (w, -w):
            draw_polyline(img, frame, path.offset(side).points(), surface.line_rgb, surface.line_width_m)
        for piece in dashes(path, DASH_ON_M, DASH_OFF_M):
            draw_polyline(img, frame, piece, surface.line_rgb, surface.line_width_m)
    return img


@lru_cache(maxsize=8)
def town_texture(name: str, texel_m: float = 0.01, winter: bool = True,
                 surface: Surface = Surface()) -> tuple[np.ndarray, TextureFrame]:
    """Cached clean texture of a named town (treat the array as read-only)."""
    img, frame = paint_town(load_town(name), texel_m, winter, surface)
    img.setflags(write=False)
    return img, frame


@lru_cache(maxsize=4)
def bare_texture(name: str, texel_m: float = 0.01, surface: Surface = Surface(kind="tatami")) -> np.ndarray:
    """The ground under the markings (to erase markings down to the mats)."""
    frame = frame_for(load_town(name), texel_m)
    img = paint_tatami(frame, np.random.default_rng(zlib.crc32(load_town(name).name.encode())))
    img.setflags(write=False)
    return img


def erase_line(img: np.ndarray, frame: TextureFrame, xy: np.ndarray, width_m: float, bare: np.ndarray | None) -> None:
    """Remove the marking along ``xy``: paint asphalt over it, or copy the bare ground back."""
    if bare is None:
        draw_polyline(img, frame, xy, ASPHALT_RGB, width_m)
        return
    pts = frame.to_pixels(xy)
    lo = np.floor(pts.min(axis=0) - width_m / frame.texel_m - 2).astype(int).clip(0)
    hi = np.ceil(pts.max(axis=0) + width_m / frame.texel_m + 2).astype(int)
    hi = np.minimum(hi, [img.shape[1], img.shape[0]])
    if np.any(hi <= lo):
        return
    mask = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
    sub = TextureFrame(frame.xmin + lo[0] * frame.texel_m, frame.ymax - lo[1] * frame.texel_m, frame.texel_m,
                       mask.shape)
    draw_polyline(mask, sub, xy, 255, width_m)
    win = img[lo[1]:hi[1], lo[0]:hi[0]]
    win[mask > 0] = bare[lo[1]:hi[1], lo[0]:hi[0]][mask > 0]
