"""The classical centreline labeller of the paper: lane boundaries from the image alone, then a cubic.

Steps, for a frame whose markings are fully visible:

1. bird's-eye warp of the road ahead into a vehicle-frame grid (x forward, y left), using the
   camera's ground-plane homography;
2. paint mask: bright, unsaturated pixels with a strong horizontal gradient (colour and
   gradient thresholds);
3. boundary tracking: the left and right markings are found near y = +-W/2 in the nearest rows
   and followed row by row outwards;
4. a cubic fit to each boundary, averaged into the centreline
   ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3`` (c1 ~ tan heading, c2 = kappa/2, c3 = kappa'/6: the cubic
   expansion of a clothoid).

It is how real recordings, which have no ground truth, get labels, so it refuses (returns no
coefficients, with a reason) rather than guesses: too little paint on a side, boundaries that do
not span the look-ahead, or a fitted lane width that disagrees with the known one.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from snowlane.contract.camera import CameraConfig


@dataclass(frozen=True)
class LabellerConfig:
    lane_width_m: float = 0.40
    """Known lane width (m)."""
    x_near_m: float = 0.20
    """Nearest ground distance used (m ahead of mid-axles)."""
    x_far_m: float = 1.30
    """Farthest ground distance used (m)."""
    half_width_m: float = 0.45
    """Lateral half-extent of the bird's-eye grid (m)."""
    cell_m: float = 0.01
    """Bird's-eye grid resolution (m)."""
    min_brightness: int = 170
    """Paint: every channel at least this bright."""
    max_saturation: int = 60
    """Paint: max - min channel at most this."""
    min_gradient: float = 25.0
    """Paint: |d intensity / d y| across the marking edge at least this (grey levels per cell)."""
    search_m: float = 0.06
    """How far a boundary may move laterally between tracked rows (m)."""
    min_coverage: float = 0.35
    """Fraction of grid rows in which each boundary must be found."""
    min_span: float = 0.7
    """Fraction of the look-ahead [x_near, x_far] that each boundary's found rows must span."""
    width_tolerance_m: float = 0.05
    """Largest allowed |fitted lane width - lane_width_m| along the look-ahead (m)."""
    max_residual_m: float = 0.012
    """Largest allowed RMS distance of a boundary's samples from its cubic (m)."""
    one_side: bool = False
    """Label from one boundary and the known lane width when only one is followed (a dashed centre line, a
    missing marking); off by default: the paper's labeller needs both."""


@dataclass(frozen=True)
class Label:
    coefficients: np.ndarray | None
    """[c0, c1, c2, c3] of the centreline in the vehicle frame, or None when refused."""
    reason: str
    """'ok' or why the frame was refused."""
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    """Cubic coefficients of the two boundaries (diagnostics)."""

    @property
    def ok(self) -> bool:
        return self.coefficients is not None


class ClothoidLabeller:
    def __init__(self, camera: CameraConfig, cfg: LabellerConfig = LabellerConfig()):
        self.camera = camera
        self.cfg = cfg
        c = cfg
        self.xs = np.arange(c.x_near_m, c.x_far_m + 1e-9, c.cell_m)  # grid rows: distance ahead
        self.ys = np.arange(c.half_width_m, -c.half_width_m - 1e-9, -c.cell_m)  # grid cols: left .. right
        # grid (col, row) -> vehicle ground (x, y) -> image pixel, for a car at the origin
        grid_to_ground = np.array([[0.0, c.cell_m, c.x_near_m], [-c.cell_m, 0.0, c.half_width_m], [0, 0, 1.0]])
        self.image_from_grid = camera.ground_homography(0.0, 0.0, 0.0) @ grid_to_ground

    def birdseye(self, image: np.ndarray) -> np.ndarray:
        """The road ahead as a (len(xs), len(ys), 3) vehicle-frame grid (row 0 nearest, col 0 leftmost)."""
        return cv2.warpPerspective(image, self.image_from_grid, (len(self.ys), len(self.xs)),
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=(0, 0, 0))

    def paint_mask(self, bev: np.ndarray) -> np.ndarray:
        c = self.cfg
        lo, hi = bev.min(axis=2).astype(np.int16), bev.max(axis=2).astype(np.int16)
        grey = bev.mean(axis=2).astype(np.float32)
        grad = np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)) / 4.0
        edge = cv2.dilate((grad >= c.min_gradient).astype(np.uint8), np.ones((1, 5), np.uint8)) > 0
        return (lo >= c.min_brightness) & (hi - lo <= c.max_saturation) & edge

    def _track(self, mask: np.ndarray, y0: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) samples of the marking that starts near lateral offset ``y0``."""
        c = self.cfg
        win = int(round(c.search_m / c.cell_m))
        col = int(round((c.half_width_m - y0) / c.cell_m))
        xs, ys = [], []
        for r in range(mask.shape[0]):
            lo, hi = max(col - win, 0), min(col + win + 1, mask.shape[1])
            hits = np.flatnonzero(mask[r, lo:hi])
            if len(hits):
                col = int(round(lo + hits.mean()))
                xs.append(self.xs[r])
                ys.append(self.ys[col])
        return np.asarray(xs), np.asarray(ys)

    def label(self, image: np.ndarray) -> Label:
        c = self.cfg
        mask = self.paint_mask(self.birdseye(image))
        near = mask[: max(5, len(self.xs) // 5)].sum(axis=0)
        fits, samples, failed = {}, {}, {}
        for side, sign in (("left", 1.0), ("right", -1.0)):
            # start from the strongest paint column on this side of the car, near the expected offset
            cols = np.arange(len(self.ys))
            sel = (np.sign(self.ys) == sign) & (np.abs(np.abs(self.ys) - c.lane_width_m / 2) < c.lane_width_m / 2)
            if near[sel].max(initial=0) == 0:
                y0 = sign * c.lane_width_m / 2
            else:
                y0 = self.ys[cols[sel][np.argmax(near[sel])]]
            x, y = self._track(mask, y0)
            if len(x) < c.min_coverage * len(self.xs):
                failed[side] = f"{side} marking not visible ({len(x)} of {len(self.xs)} rows)"
                continue
            if x.max() - x.min() < c.min_span * (c.x_far_m - c.x_near_m):
                failed[side] = f"{side} marking spans only {x.max() - x.min():.2f} m of the look-ahead"
                continue
            fit = np.polynomial.polynomial.polyfit(x, y, 3)
            resid = float(np.sqrt(np.mean((np.polynomial.polynomial.polyval(x, fit) - y) ** 2)))
            if resid > c.max_residual_m:
                failed[side] = f"{side} marking is not one smooth curve (residual {resid * 100:.1f} cm)"
                continue
            fits[side], samples[side] = fit, (x, y)
        if len(fits) == 2:
            lx = np.linspace(c.x_near_m, c.x_far_m, 5)
            width = np.polynomial.polynomial.polyval(lx, fits["left"]) - np.polynomial.polynomial.polyval(lx, fits["right"])
            if np.max(np.abs(width - c.lane_width_m)) > c.width_tolerance_m:
                return Label(None, f"fitted lane width {width.min():.3f}-{width.max():.3f} m disagrees with {c.lane_width_m} m")
            return Label((fits["left"] + fits["right"]) / 2.0, "ok", fits["left"], fits["right"])
        if len(fits) == 1 and c.one_side:
            side = next(iter(fits))
            return Label(self._from_one_side(fits[side], 1.0 if side == "left" else -1.0), f"ok ({side} marking only)",
                         fits.get("left"), fits.get("right"))
        return Label(None, failed.get("left") or failed["right"])

    def _from_one_side(self, fit: np.ndarray, sign: float) -> np.ndarray:
        """The centreline half a lane width inside one boundary, along its normal."""
        c = self.cfg
        x = np.linspace(c.x_near_m, c.x_far_m, 23)
        y = np.polynomial.polynomial.polyval(x, fit)
        slope = np.polynomial.polynomial.polyval(x, np.polynomial.polynomial.polyder(fit))
        norm = np.sqrt(1 + slope ** 2)
        half = -sign * c.lane_width_m / 2  # inward: right of the left marking, left of the right one
        return np.polynomial.polynomial.polyfit(x - half * slope / norm, y + half / norm, 3)
