"""A reality profile's track features, laid on an episode's road texture: stretches of missing
marking, oil patches (drawn where their low friction is), specular glare and objects at the edges.

Everything is flat on the ground (the fast renderer draws the ground only): an 'object at the
edge' is something lying there that hides the marking under it.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from snowlane.sim.route import Route
from snowlane.sim.snow import SnowConfig, hide_markers
from snowlane.sim.texture import TextureFrame
from snowlane.sim.town import Town
from snowlane.sim.world import FrictionPatch

OIL_RGB = (58, 50, 40)


def oil_patches(route: Route, count: int, mu: float, rng: np.random.Generator) -> list[FrictionPatch]:
    """``count`` oil patches on the route's lane (0.12-0.25 m across)."""
    out = []
    for _ in range(count):
        x, y, _ = route.path.at(float(rng.uniform(0.15, 0.9) * route.length))
        out.append(FrictionPatch(x, y, float(rng.uniform(0.06, 0.125)), mu, "oil"))
    return out


def _ellipse(img: np.ndarray, frame: TextureFrame, x: float, y: float, ax_m: float, ay_m: float, angle_deg: float,
             rgb, alpha: float) -> None:
    c = frame.to_pixels(np.array([x, y]))
    axes = (max(1, int(ax_m / frame.texel_m)), max(1, int(ay_m / frame.texel_m)))
    r = int(max(axes)) + 2
    x0, y0 = int(c[0]) - r, int(c[1]) - r
    if x0 < 0 or y0 < 0 or x0 + 2 * r >= img.shape[1] or y0 + 2 * r >= img.shape[0]:
        return
    win = img[y0:y0 + 2 * r, x0:x0 + 2 * r]
    mask = np.zeros(win.shape[:2], np.float32)
    cv2.ellipse(mask, (r, r), axes, angle_deg, 0, 360, 1.0, -1, cv2.LINE_AA)
    mask = cv2.GaussianBlur(mask, (0, 0), max(1.0, 0.2 * min(axes)))[..., None] * alpha
    win[:] = (win * (1 - mask) + np.asarray(rgb, np.float32) * mask).astype(np.uint8)


def paint_features(img: np.ndarray, frame: TextureFrame, route: Route, town: Town, track, oil: list[FrictionPatch],
                   rng: np.random.Generator, bare: np.ndarray | None) -> list[dict]:
    """Lay ``track``'s features along ``route`` in place (``oil``: the profile's oil patches, drawn where
    they are); what was laid, for the truth."""
    laid = []
    w = town.lane_width_m
    if track.missing_segments:
        gone = hide_markers(img, frame, route, town, SnowConfig(), rng, track.line_width_m, bare,
                            count=track.missing_segments)
        laid += [{"kind": "missing", **g} for g in gone]
    for q in oil:
        _ellipse(img, frame, q.x, q.y, q.radius_m, q.radius_m * 0.7, float(rng.uniform(0, 180)), OIL_RGB, 0.75)
        laid.append({"kind": "oil", "x": q.x, "y": q.y, "r": q.radius_m})
    per_10m = route.length / 10.0
    for _ in range(int(round(track.glare_spots * per_10m))):
        s = float(rng.uniform(0, route.length))
        x, y, th = route.path.at(s)
        off = float(rng.uniform(-w, w))
        gx, gy = x - off * math.sin(th), y + off * math.cos(th)
        _ellipse(img, frame, gx, gy, float(rng.uniform(0.05, 0.15)), float(rng.uniform(0.02, 0.05)),
                 float(rng.uniform(0, 180)), (250, 250, 246), 0.85)
        laid.append({"kind": "glare", "x": gx, "y": gy})
    for _ in range(int(round(track.occluders * per_10m))):
        s = float(rng.uniform(0, route.length))
        x, y, th = route.path.at(s)
        side = 1.0 if rng.random() < 0.5 else -1.0
        off = side * (w / 2 + float(rng.uniform(0.0, 0.06)))  # straddling the route's edge marking
        ox, oy = x - off * math.sin(th), y + off * math.cos(th)
        rgb = tuple(int(v) for v in rng.integers(20, 120, 3))
        _ellipse(img, frame, ox, oy, float(rng.uniform(0.05, 0.1)), float(rng.uniform(0.04, 0.08)),
                 math.degrees(th) + float(rng.uniform(-30, 30)), rgb, 1.0)
        laid.append({"kind": "occluder", "x": ox, "y": oy})
    return laid
