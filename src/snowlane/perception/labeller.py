"""The classical centreline labeller of the paper: lane boundaries from the image alone, then a cubic.

Steps, for a frame whose markings are visible (solid or dashed):

1. bird's-eye warp of the road ahead into a vehicle-frame grid (x forward, y left), using the
   camera's ground-plane homography;
2. marking evidence: a ridge filter across each row (a cell brighter than the road a marking's
   width to its left and to its right; Nieto et al.'s step-row filter), kept where the cell is
   bright and unsaturated (white paint or tape, not yellow mats or dark cloth);
3. a joint search over lanes of the known width: each hypothesis (a centreline parabola) puts
   both boundaries half a lane width to either side, and scores the evidence along them; dashes,
   glare and snow streaks cost a hypothesis little, a whole other lane is outside the search;
4. the boundary cells near the best hypothesis, each side fitted with a cubic and averaged into the
   centreline ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3`` (c1 ~ tan heading, c2 = kappa/2,
   c3 = kappa'/6: the cubic expansion of a clothoid).

It is how real recordings, which have no ground truth, get labels, so it refuses (returns no
coefficients, with a reason) rather than guesses: too little marking found along a side,
boundaries that do not span the look-ahead or are not smooth, or a fitted lane width that
disagrees with the known one.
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
    x_far_m: float = 1.2
    """Farthest ground distance used (m; a 224 px frame blurs markings beyond about 1 m, and 1.0 put c0, the
    fit extrapolated back to the car, 4.7 cm off on clean tatami frames; 1.2: 1.3 cm)."""
    half_width_m: float = 0.45
    """Lateral half-extent of the bird's-eye grid (m)."""
    cell_m: float = 0.01
    """Bird's-eye grid resolution (m)."""
    min_brightness: int = 130
    """Paint: every channel at least this bright."""
    max_saturation: int = 60
    """Paint: max - min channel at most this."""
    min_contrast: float = 18.0
    """Paint: brighter than the road on both sides (a marking's width away) by at least this (grey levels)."""
    ridge_m: float = 0.09
    """Farthest the road is sampled to each side of a cell by the ridge filter (m; it also tries a third and two
    thirds of it): markings up to about twice this wide, as blurred in the bird's-eye view, are found."""
    max_offset_m: float = 0.22
    """Largest |c0| searched: the car is inside its lane."""
    max_rival: float = 0.55
    """Refuse when a lane elsewhere scores this fraction of the best one (snow, glare: evidence everywhere)."""
    search_m: float = 0.025
    """Boundary cells are taken this close to the best hypothesis (m)."""
    min_coverage: float = 0.25
    """Fraction of the look-ahead's rows in which each boundary must show a marking (dashes: about half)."""
    min_span: float = 0.5
    """Fraction of the look-ahead [x_near, x_far] that each boundary's found rows must span."""
    width_tolerance_m: float = 0.05
    """Largest allowed |fitted lane width - lane_width_m| along the look-ahead (m)."""
    max_residual_m: float = 0.012
    """Largest allowed RMS distance of a boundary's samples from its cubic (m)."""
    degree: int = 2
    """Polynomial degree of each boundary's fit (2: c3 = 0, steadier where the markings are seen over a short
    stretch; the fit is extrapolated back to x = 0 for c0)."""
    one_side: bool = False
    """Label from one boundary and the known lane width when only one is found (a missing marking); off by
    default: the paper's labeller needs both."""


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
        """Ridge evidence in [0, 1] per grid cell (see the module doc); 0 off the warped area."""
        c = self.cfg
        lo, hi = bev.min(axis=2).astype(np.int16), bev.max(axis=2).astype(np.int16)
        grey = bev.mean(axis=2).astype(np.float32)
        ridge = np.full(grey.shape, -np.inf, np.float32)
        kmax = max(int(round(c.ridge_m / c.cell_m)), 1)
        for k in range(max(kmax // 3, 1), kmax + 1, max(kmax // 3, 1)):  # markings of any width up to 2 ridge_m
            pad = np.pad(grey, ((0, 0), (k, k)), mode="edge")
            ridge = np.maximum(ridge, np.minimum(grey - pad[:, :-2 * k], grey - pad[:, 2 * k:]))
        paint = (lo >= c.min_brightness) & (hi - lo <= c.max_saturation) & (bev.max(axis=2) > 0)
        return np.where(paint, np.clip((ridge - c.min_contrast) / c.min_contrast + 1.0, 0.0, 2.0) / 2.0, 0.0) \
            * (ridge >= c.min_contrast)

    def _boundary_cols(self, coef: np.ndarray, xs: np.ndarray, sign: float) -> np.ndarray:
        """Grid columns (float) of the boundary half a lane to the ``sign`` side of centreline parabolas.

        ``coef`` (..., 3): hypotheses; returns (..., len(xs))."""
        c = self.cfg
        y = coef[..., 0:1] + coef[..., 1:2] * xs + coef[..., 2:3] * xs ** 2
        slope = coef[..., 1:2] + 2 * coef[..., 2:3] * xs
        yb = y + sign * 0.5 * c.lane_width_m * np.sqrt(1 + slope ** 2)
        return (c.half_width_m - yb) / c.cell_m

    def _score(self, ev: np.ndarray, grid: list[np.ndarray], rows: np.ndarray) -> np.ndarray:
        """Evidence along both boundaries of each hypothesis of the grid ``[c0s, c1s, c2s]`` (scores in the order of
        ``np.meshgrid(*grid, indexing="ij")``, flattened): per side, the mean over rows of the best cell within a cell
        of the boundary; the hypothesis scores the weaker side plus a tenth of the stronger. A boundary's column is
        ``(half_width - c0 - f(c1, c2, x)) / cell``, so the curved part ``f`` (the normal's square root) is worked out
        once per (c1, c2) and only the offset's subtraction, the rounding and the look-up run over every hypothesis."""
        c = self.cfg
        c0s, c1s, c2s = (np.asarray(g, dtype=float) for g in grid)
        xs = self.xs[rows]
        n = ev.shape[1]
        # near[r, c + 2]: the best cell among columns c-1, c, c+1 (0 outside the grid), for c in [-2, n + 1]
        padded = np.pad(ev[rows].astype(float), ((0, 0), (2, 2)))
        near = np.zeros_like(padded)
        near[:, 1:-1] = np.maximum(np.maximum(padded[:, :-2], padded[:, 1:-1]), padded[:, 2:])
        flat = near.ravel()
        row_start = (np.arange(len(rows)) * near.shape[1]).astype(np.intp)
        c1, c2 = (g.reshape(-1, 1) for g in np.meshgrid(c1s, c2s, indexing="ij"))  # (P, 1), P = len(c1s) * len(c2s)
        bend = c1 * xs + c2 * xs ** 2
        half = 0.5 * c.lane_width_m * np.sqrt(1 + (c1 + 2 * c2 * xs) ** 2)
        start = ((c.half_width_m - c0s) / c.cell_m + 2)[:, None, None]  # + 2: near's padding
        sides = []
        for sign in (1.0, -1.0):
            curve = (bend + sign * half) / c.cell_m  # (P, R)
            col = np.rint(start - curve[None])  # (len(c0s), P, R)
            np.clip(col, 0, n + 3, out=col)
            sides.append(flat[col.astype(np.intp) + row_start].mean(axis=-1).ravel())
        lo, hi = np.minimum(*sides), np.maximum(*sides)
        return (hi if c.one_side else lo) + 0.1 * (lo if c.one_side else hi)

    def _search(self, ev: np.ndarray) -> tuple[np.ndarray, float]:
        """The best centreline parabola (c0, c1, c2), from a coarse grid refined around its best, and how well the
        best lane elsewhere (its centre 8 cm or more away, 0.6 m ahead) scores against it (0..1; 1: ambiguous)."""
        c = self.cfg
        rows = np.arange(0, len(self.xs), 2)
        grid = [np.arange(-c.max_offset_m, c.max_offset_m + 1e-9, 0.02), np.linspace(-0.6, 0.6, 25),
                np.linspace(-1.5, 1.5, 13)]
        hyps = np.stack(np.meshgrid(*grid, indexing="ij"), axis=-1).reshape(-1, 3)
        score = self._score(ev, grid, rows)
        k = int(np.argmax(score))
        at = hyps[:, 0] + 0.6 * hyps[:, 1] + 0.36 * hyps[:, 2]
        elsewhere = np.abs(at - at[k]) >= 0.08
        rival = float(score[elsewhere].max(initial=0.0) / max(score[k], 1e-9))
        best = hyps[k]
        fine = [best[0] + np.linspace(-0.02, 0.02, 9), best[1] + np.linspace(-0.05, 0.05, 11),
                best[2] + np.linspace(-0.25, 0.25, 11)]
        hyps = np.stack(np.meshgrid(*fine, indexing="ij"), axis=-1).reshape(-1, 3)
        return hyps[np.argmax(self._score(ev, fine, rows))], rival

    def _side_samples(self, ev: np.ndarray, hyp: np.ndarray, sign: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of the evidence peak per row within ``search_m`` of the hypothesised boundary: the evidence-weighted
        mean column of the cells within the window, in rows where any of them shows evidence."""
        c = self.cfg
        centre = np.rint(self._boundary_cols(hyp[None], self.xs, sign)[0]).astype(np.intp)
        win = int(round(c.search_m / c.cell_m))
        cols = centre[:, None] + np.arange(-win, win + 1)  # (rows, window)
        inside = (cols >= 0) & (cols < ev.shape[1])
        seg = np.where(inside, ev[np.arange(len(cols))[:, None], np.clip(cols, 0, ev.shape[1] - 1)], 0)
        total = seg.sum(axis=1)
        seen = total > 0
        mean_col = (seg[seen] * cols[seen]).sum(axis=1) / total[seen]
        return self.xs[seen], c.half_width_m - mean_col * c.cell_m

    def label(self, image: np.ndarray) -> Label:
        c = self.cfg
        ev = self.paint_mask(self.birdseye(image))
        hyp, rival = self._search(ev)
        fits, failed = {}, {}
        for side, sign in (("left", 1.0), ("right", -1.0)):
            x, y = self._side_samples(ev, hyp, sign)
            if len(x) < c.min_coverage * len(self.xs):
                failed[side] = f"{side} marking not visible ({len(x)} of {len(self.xs)} rows)"
                continue
            if x.max() - x.min() < c.min_span * (c.x_far_m - c.x_near_m):
                failed[side] = f"{side} marking spans only {x.max() - x.min():.2f} m of the look-ahead"
                continue
            fit = np.polynomial.polynomial.polyfit(x, y, c.degree)
            fit = np.pad(fit, (0, 4 - len(fit)))
            resid = float(np.sqrt(np.mean((np.polynomial.polynomial.polyval(x, fit) - y) ** 2)))
            if resid > c.max_residual_m:
                failed[side] = f"{side} marking is not one smooth curve (residual {resid * 100:.1f} cm)"
                continue
            fits[side] = fit
        if len(fits) == 2 and rival > c.max_rival:
            return Label(None, f"ambiguous: a lane 8 cm or more away explains the markings {rival:.0%} as well")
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
