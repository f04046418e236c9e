"""Snow, in three independent seeded parts.

* :class:`Snowfall`: falling flakes composited into the camera image Snow100K-style,
  ``x = a * z + y * (1 - z)`` (``z`` the flake mask, ``a`` the flake brightness), over
  haze ``I = K * T + A * (1 - T)`` with transmission ``T = exp(-beta * range)``.
  Flake layers follow the imgaug recipe: sparse noise, blur, motion blur along the
  fall direction, threshold.
* :func:`cover_road`: snow on the road texture: drifts, tyre tracks, snow over
  stretches of edge line.
* :func:`hide_markers`: one or two lane markers removed on one or both sides of the
  route at random (the paper's training perturbation).

The same frame can therefore be rendered clean (no flakes, no haze) and snowy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.sim.route import Route
from snowlane.sim.texture import LINE_WIDTH_M, TextureFrame, draw_polyline, erase_line
from snowlane.sim.town import Town

SNOW_RGB = (232, 235, 240)
SNOW_LEVELS = ("none", "light", "heavy")


@dataclass(frozen=True)
class SnowConfig:
    """All snow parameters; :func:`snow_preset` gives the named levels."""

    flake_layers: int = 0
    """Number of falling-flake layers (0: no snowfall)."""
    flake_density: float = 0.0
    """Fraction of pixels seeding a flake in the nearest layer."""
    flake_size_px: float = 0.6
    """Blur sigma of the nearest layer's flakes at 84 px width (scaled with the image)."""
    flake_brightness: float = 0.9
    """Flake intensity ``a`` (0..1 of white)."""
    fall_angle_deg: float = 15.0
    """Fall direction from vertical (deg); motion blur follows it."""
    motion_blur_px: int = 3
    """Motion-blur length of the nearest layer at 84 px width."""
    fall_speed_px: float = 6.0
    """Downward shift of the nearest layer per frame at 84 px width."""
    haze_beta: float = 0.0
    """Haze extinction (1/m); 0 is clear."""
    haze_rgb: tuple[int, int, int] = (205, 210, 218)
    """Airlight colour ``A``."""
    cover: float = 0.0
    """Snow cover on the road, 0 (bare) to 1 (white except tyre tracks)."""
    drifts: int = 0
    """Number of snow drifts (patches) laid on the route."""
    buried_edge_m: float = 0.0
    """Total length of edge line buried under snow along the route (m)."""
    hidden_markers: int = 0
    """Lane markers removed along the route (0, 1 or 2), on one or both sides."""

    def validate(self) -> None:
        if self.flake_layers < 0 or not 0.0 <= self.flake_density <= 0.2:
            raise ValueError("snow flake_layers must be >= 0 and flake_density in [0, 0.2]")
        if not 0.0 <= self.cover <= 1.0:
            raise ValueError(f"snow cover must be in [0, 1], got {self.cover}")
        if self.haze_beta < 0:
            raise ValueError(f"snow haze_beta must be >= 0, got {self.haze_beta}")
        if self.hidden_markers not in (0, 1, 2):
            raise ValueError(f"snow hidden_markers must be 0, 1 or 2, got {self.hidden_markers}")


def snow_preset(level: str) -> SnowConfig:
    """``none``, ``light`` or ``heavy``."""
    if level == "none":
        return SnowConfig()
    if level == "light":
        return SnowConfig(flake_layers=2, flake_density=0.0025, flake_size_px=0.5, motion_blur_px=2,
                          haze_beta=0.06, cover=0.25, drifts=4, buried_edge_m=2.0, hidden_markers=1)
    if level == "heavy":
        return SnowConfig(flake_layers=3, flake_density=0.006, flake_size_px=0.7, motion_blur_px=3,
                          haze_beta=0.18, cover=0.55, drifts=10, buried_edge_m=6.0, hidden_markers=2)
    raise ValueError(f"unknown snow level {level!r}: choose one of {', '.join(SNOW_LEVELS)}")


class Snowfall:
    """Falling flakes and haze for one camera; layers are drawn once per episode from a seed."""

    def __init__(self, cfg: SnowConfig, camera: CameraConfig, seed: int):
        cfg.validate()
        self.cfg = cfg
        self.camera = camera
        h, w = camera.height, camera.width
        scale = w / 84.0
        rng = np.random.default_rng(seed)
        self.layers = []  # (mask tile of 2H x W float32, fall speed px/frame, horizontal drift)
        for k in range(cfg.flake_layers):
            depth = 1.0 / (1 + k)  # farther layers: smaller, sparser, slower
            # density is per 84x84-equivalent pixel, so a frame holds the same flakes at any resolution
            seed_p = cfg.flake_density * (0.6 + 0.4 * depth) / scale ** 2
            tile = (rng.random((2 * h, w)) < seed_p).astype(np.float32)
            sigma = max(0.35, cfg.flake_size_px * scale * depth)
            tile = cv2.GaussianBlur(tile, (0, 0), sigma)
            length = max(1, int(round(cfg.motion_blur_px * scale * depth)))
            tile = cv2.filter2D(tile, -1, _motion_kernel(length, cfg.fall_angle_deg))
            one = cv2.filter2D(cv2.GaussianBlur(_dot(sigma, length), (0, 0), sigma), -1,
                               _motion_kernel(length, cfg.fall_angle_deg))
            tile = np.clip(tile / (0.8 * float(one.max())), 0.0, 1.0)  # opaque cores, soft rims
            speed = cfg.fall_speed_px * scale * depth
            drift = speed * math.tan(math.radians(cfg.fall_angle_deg))
            tile = np.ascontiguousarray(np.tile(tile, (1, 2)))  # 2H x 2W: any shift is a plain slice
            self.layers.append((tile, speed, drift))
        rng_m = camera.row_ground_range()
        trans = np.exp(-cfg.haze_beta * np.where(np.isfinite(rng_m), rng_m, 1e3))
        trans[: int(np.count_nonzero(~(rng_m < camera.far_m)))] = math.exp(-cfg.haze_beta * camera.far_m)
        self.transmission = np.ascontiguousarray(np.repeat(trans.astype(np.float32)[:, None], w, axis=1))
        self._haze = np.empty((h, w, 3), np.uint8)
        self._haze[:] = cfg.haze_rgb
        self._flake = np.full((h, w, 3), int(round(255 * cfg.flake_brightness)), np.uint8)

    @property
    def active(self) -> bool:
        return bool(self.layers) or self.cfg.haze_beta > 0

    def apply(self, image: np.ndarray, frame_index: int) -> np.ndarray:
        """The snowy version of a clean RGB uint8 image at a given frame number."""
        if not self.active:
            return image
        img = image
        if self.cfg.haze_beta > 0:  # I = K T + A (1 - T)
            img = cv2.blendLinear(img, self._haze, self.transmission, 1.0 - self.transmission)
        if self.layers:
            h, w = self.camera.height, self.camera.width
            z = None
            for tile, speed, drift in self.layers:
                r0 = int(round(frame_index * speed)) % h  # flakes fall: the window slides up the tile
                c0 = int(round(frame_index * drift)) % w
                win = tile[h - r0: 2 * h - r0, c0: c0 + w]
                z = win.copy() if z is None else np.maximum(z, win, out=z)
            img = cv2.blendLinear(self._flake, img, z, 1.0 - z)  # x = a z + y (1 - z)
        return img


def _dot(sigma: float, length: int) -> np.ndarray:
    n = 2 * int(3 * sigma + length) + 3
    img = np.zeros((n, n), np.float32)
    img[n // 2, n // 2] = 1.0
    return img


def _motion_kernel(length: int, angle_deg: float) -> np.ndarray:
    k = np.zeros((2 * length + 1, 2 * length + 1), np.float32)
    a = math.radians(angle_deg)
    for t in np.linspace(-length, length, 4 * length + 1):
        k[int(round(length + t * math.cos(a))), int(round(length + t * math.sin(a)))] = 1.0
    return k / k.sum()


def _route_stretch(route: Route, rng: np.random.Generator, length_m: float) -> tuple[float, float]:
    s0 = float(rng.uniform(0.0, max(route.length - length_m, 0.0)))
    return s0, s0 + length_m


def hide_markers(img: np.ndarray, frame: TextureFrame, route: Route, town: Town, cfg: SnowConfig,
                 rng: np.random.Generator, line_width_m: float = LINE_WIDTH_M, bare: np.ndarray | None = None,
                 count: int | None = None) -> list[dict]:
    """Paint over ``cfg.hidden_markers`` stretches of lane marking along the route.

    Each removal takes the left, the right or both boundaries of the route's lane
    over 0.6-2.0 m. Returns what was removed (side, start and end arc length).
    """
    removed = []
    w = town.lane_width_m
    for _ in range(cfg.hidden_markers if count is None else count):
        side = ("left", "right", "both")[int(rng.integers(3))]
        s0, s1 = _route_stretch(route, rng, float(rng.uniform(0.6, 2.0)))
        part = route.path.slice(s0, s1)
        for name, off in (("left", w / 2), ("right", -w / 2)):
            if side in (name, "both"):
                erase_line(img, frame, part.offset(off).points(), 2.2 * line_width_m, bare)
        removed.append({"side": side, "s0": s0, "s1": s1})
    return removed


def _noisy_cover(shape: tuple[int, int], cover: float, rng: np.random.Generator) -> np.ndarray:
    """An even snow cover ``cover`` (0..1) broken by smooth noise (6 cells across), as a float32 mask."""
    noise = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 6)
    return np.full(shape, cover, np.float32) * np.clip(1.0 + 0.6 * (noise - noise.mean()) / (noise.std() + 1e-6), 0.2, 1.4)


def cover_road(img: np.ndarray, frame: TextureFrame, route: Route, town: Town, cfg: SnowConfig,
               rng: np.random.Generator) -> None:
    """Lay snow on the texture in place: an even cover with tyre tracks, drifts, buried edges."""
    if cfg.cover <= 0 and cfg.drifts == 0 and cfg.buried_edge_m <= 0:
        return
    rows, cols = img.shape[:2]
    q = 2  # the cover mask is built at half resolution and smoothed up
    small = replace(frame, texel_m=frame.texel_m * q, shape=(rows // q + 1, cols // q + 1))
    mask = _noisy_cover(small.shape, cfg.cover, rng)
    w = town.lane_width_m
    track = 0.16  # wheel track of passing cars (m)
    for lane in town.lanes:  # tyre tracks: bare asphalt where wheels run
        for side in (track / 2, -track / 2):
            pts = lane.path.offset(side).points()[::4]
            draw_polyline(mask, small, pts, 0.1 * cfg.cover, 0.055)
    for _ in range(cfg.drifts):
        s = float(rng.uniform(0, route.length))
        x, y, th = route.path.at(s)
        off = float(rng.uniform(-w, w))
        cx, cy = x - off * math.sin(th), y + off * math.cos(th)
        c = small.to_pixels(np.array([cx, cy]))
        axes = (max(1, int(rng.uniform(0.2, 0.6) / small.texel_m)), max(1, int(rng.uniform(0.1, 0.3) / small.texel_m)))
        cv2.ellipse(mask, (int(c[0]), int(c[1])), axes, math.degrees(-th), 0, 360, 1.0, -1)
    mask = cv2.GaussianBlur(mask, (0, 0), 1.0)
    alpha = cv2.resize(mask, (small.shape[1] * q, small.shape[0] * q), interpolation=cv2.INTER_LINEAR)
    alpha = np.ascontiguousarray(np.clip(alpha[:rows, :cols], 0.0, 1.0))
    snow = np.empty_like(img)
    snow[:] = SNOW_RGB
    img[:] = cv2.blendLinear(img, snow, 1.0 - alpha, alpha)
    remaining = cfg.buried_edge_m
    while remaining > 0.05:  # edge lines buried under windrows
        length = min(remaining, float(rng.uniform(0.5, 2.0)))
        s0, s1 = _route_stretch(route, rng, length)
        draw_polyline(img, frame, route.path.slice(s0, s1).offset(-w / 2).points(), SNOW_RGB, 3 * LINE_WIDTH_M)
        remaining -= length


SNOW_OVER_GRID_M = 0.02
"""Texel of the ground-plane mask :func:`snow_over` lays (m): the cover's noise and drifts are built on the ground
at the texture's cover resolution (:func:`cover_road`'s half-resolution mask) and then seen through the camera."""


def frame_colours(image: np.ndarray, camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """(snow, airlight) RGB of a frame as its own camera renders them: the mean of the ground's brightest 1 % of
    pixels (snow and lane paint: the whitest things on a road) and the mean of the rows above the horizon (the
    frame's own haze colour; the snow colour where the frame shows no sky)."""
    ground = np.isfinite(camera.row_ground_depth())
    px = image[ground].reshape(-1, 3).astype(np.float32)
    lum = px @ np.array([0.299, 0.587, 0.114], np.float32)
    snow = px[lum >= np.quantile(lum, 0.99)].mean(axis=0)
    sky = image[~ground].reshape(-1, 3).astype(np.float32)
    return snow, (sky.mean(axis=0) if len(sky) else snow)


def snow_over(image: np.ndarray, cfg: SnowConfig, rng: np.random.Generator, camera: CameraConfig | None = None,
              route_m: float = 40.0) -> np.ndarray:
    """More snow laid over a frame a camera has already taken (a car's recorded frame, rectified to the twin's
    camera): the cover, drifts and haze of ``cfg`` and one frame of its falling flakes, in the frame's own
    colours (:func:`frame_colours`), so the same model that snows the twin's roads snows a reality's frames.

    The cover is built on the ground plane (an even layer of ``cfg.cover`` broken by smooth noise, as
    :func:`cover_road` lays it, plus the drifts a frame's stretch of road would hold: ``cfg.drifts`` per
    ``route_m`` metres of route) and seen through the camera's ground homography, so it thins and shrinks with
    distance as snow on the road does; the rows above the horizon get haze and flakes only. The road geometry is
    unchanged: a frame's centreline label stays its label. Tyre tracks and buried edge lines are not laid (where
    the road's lanes and edges are is not known from a frame)."""
    cfg.validate()
    h, w = image.shape[:2]
    cam = replace(camera or CameraConfig(), width=w, height=h)
    snow_rgb, sky_rgb = frame_colours(image, cam)
    img = image.copy()
    t = SNOW_OVER_GRID_M
    if cfg.cover > 0 or cfg.drifts > 0:
        half_w = min(cam.far_m * math.tan(math.radians(cam.hfov_deg) / 2), 6.0)
        rows, cols = int(cam.far_m / t), int(2 * half_w / t)
        mask = _noisy_cover((rows, cols), cfg.cover, rng)
        for _ in range(int(rng.poisson(cfg.drifts * cam.far_m / 3.0 / route_m))):  # drifts near enough to show
            x, y = rng.uniform(0.2, cam.far_m / 3.0), rng.uniform(-1.5, 1.5)
            axes = (max(1, int(rng.uniform(0.2, 0.6) / t)), max(1, int(rng.uniform(0.1, 0.3) / t)))
            cv2.ellipse(mask, (int((half_w - y) / t), int((cam.far_m - x) / t)), axes,
                        float(rng.uniform(60, 120)), 0, 360, 1.0, -1)
        mask = cv2.GaussianBlur(mask, (0, 0), 1.0)
        # mask pixel (col, row) -> ground (x forward, y left) -> image
        grid = np.array([[0.0, -t, cam.far_m], [-t, 0.0, half_w], [0.0, 0.0, 1.0]])
        alpha = cv2.warpPerspective(mask, cam.ground_homography(0.0, 0.0, 0.0) @ grid, (w, h), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        alpha[~np.isfinite(cam.row_ground_depth())] = 0.0
        alpha = np.clip(alpha, 0.0, 1.0)[..., None]
        img = (img * (1.0 - alpha) + snow_rgb * alpha + 0.5).clip(0, 255).astype(np.uint8)
    flakes = replace(cfg, haze_rgb=tuple(int(c) for c in sky_rgb), flake_brightness=float(snow_rgb.mean()) / 255.0)
    fall = Snowfall(flakes, cam, int(rng.integers(2 ** 31)))
    return fall.apply(img, int(rng.integers(1000)))


def snowier(cfg: SnowConfig, strength: float) -> SnowConfig:
    """``cfg`` scaled by ``strength`` in [0, 1]: cover, drift count, haze and flake density (0: no snow added)."""
    return replace(cfg, cover=cfg.cover * strength, drifts=int(round(cfg.drifts * strength)),
                   haze_beta=cfg.haze_beta * strength, flake_density=cfg.flake_density * strength,
                   flake_layers=cfg.flake_layers if strength > 0 else 0)
