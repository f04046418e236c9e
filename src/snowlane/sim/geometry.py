"""Planar curves: dense sampled paths, clothoid turns and rounded polylines.

A :class:`Path` is a curve sampled every few millimetres with arc length ``s``,
position ``(x, y)``, heading ``theta`` and curvature ``kappa``. Roads are built as
*curvature profiles* (straight, clothoid, arc, clothoid, straight, ...) integrated
once, so every road is G2-continuous (heading and curvature continuous), which is
how real roads are laid out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SAMPLE_SPACING_M = 0.005
"""Arc-length spacing of the dense samples of every path (m)."""


def wrap_angle(a):
    """Wrap an angle (or array of angles) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Path:
    """A densely sampled planar curve; all arrays have the same length."""

    s: np.ndarray
    """Arc length from the start (m)."""
    x: np.ndarray
    """World x (m)."""
    y: np.ndarray
    """World y (m)."""
    theta: np.ndarray
    """Heading (rad, counter-clockwise from +x)."""
    kappa: np.ndarray
    """Signed curvature (1/m, + turns left)."""

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def start(self) -> tuple[float, float, float]:
        return float(self.x[0]), float(self.y[0]), float(self.theta[0])

    @property
    def end(self) -> tuple[float, float, float]:
        return float(self.x[-1]), float(self.y[-1]), float(self.theta[-1])

    def points(self) -> np.ndarray:
        return np.stack([self.x, self.y], axis=1)

    def offset(self, d: float) -> Path:
        """The parallel curve ``d`` metres to the left (negative: right)."""
        nx, ny = -np.sin(self.theta), np.cos(self.theta)
        x, y = self.x + d * nx, self.y + d * ny
        kappa = self.kappa / (1.0 - d * self.kappa)
        return _from_xy_theta_kappa(x, y, self.theta.copy(), kappa)

    def reversed(self) -> Path:
        return _from_xy_theta_kappa(
            self.x[::-1].copy(), self.y[::-1].copy(),
            wrap_angle(self.theta[::-1] + np.pi), -self.kappa[::-1].copy())

    def slice(self, s0: float, s1: float) -> Path:
        """The part between arc lengths ``s0`` and ``s1`` (clamped to the path)."""
        i0 = int(np.searchsorted(self.s, max(s0, 0.0), side="left"))
        i1 = int(np.searchsorted(self.s, min(s1, self.length), side="right"))
        i1 = max(i1, i0 + 2)
        return _from_xy_theta_kappa(self.x[i0:i1], self.y[i0:i1], self.theta[i0:i1],
                                    self.kappa[i0:i1])

    def at(self, s: float) -> tuple[float, float, float]:
        """Interpolated pose ``(x, y, theta)`` at arc length ``s``."""
        s = float(np.clip(s, 0.0, self.length))
        x = float(np.interp(s, self.s, self.x))
        y = float(np.interp(s, self.s, self.y))
        i = min(int(np.searchsorted(self.s, s)), len(self.s) - 1)
        return x, y, float(self.theta[i])


def _from_xy_theta_kappa(x, y, theta, kappa) -> Path:
    ds = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(ds)])
    return Path(s=s, x=np.asarray(x, float), y=np.asarray(y, float),
                theta=np.asarray(theta, float), kappa=np.asarray(kappa, float))


def concatenate(paths: list[Path]) -> Path:
    """Join paths end to start (each must start where the previous one ends)."""
    xs, ys, ts, ks = [], [], [], []
    for i, p in enumerate(paths):
        cut = 1 if i > 0 else 0  # drop the joint sample shared with the previous path
        xs.append(p.x[cut:]); ys.append(p.y[cut:]); ts.append(p.theta[cut:]); ks.append(p.kappa[cut:])
    return _from_xy_theta_kappa(np.concatenate(xs), np.concatenate(ys),
                                np.concatenate(ts), np.concatenate(ks))


def integrate_curvature(x0: float, y0: float, theta0: float, pieces: list[tuple[float, float, float]],
                        ds: float = SAMPLE_SPACING_M) -> Path:
    """Integrate a piecewise-linear curvature profile.

    ``pieces`` are ``(length_m, kappa_start, kappa_end)``: a straight is ``(L, 0, 0)``,
    an arc ``(L, k, k)``, a clothoid ``(L, k0, k1)`` (curvature linear in arc length).
    Heading is integrated exactly per sample; position with the midpoint heading.
    """
    kappas = [np.array([pieces[0][1] if pieces else 0.0])]
    mids = [np.zeros(1)]  # curvature at the middle of each step: exact for linear profiles
    steps = [np.zeros(1)]
    for length, k0, k1 in pieces:
        if length <= 1e-12:
            continue
        n = max(1, int(math.ceil(length / ds)))
        i = np.arange(1, n + 1)
        kappas.append(k0 + (k1 - k0) * i / n)
        mids.append(k0 + (k1 - k0) * (i - 0.5) / n)
        steps.append(np.full(n, length / n))
    kappa = np.concatenate(kappas)
    step = np.concatenate(steps)
    dtheta = np.concatenate(mids) * step
    theta = theta0 + np.cumsum(dtheta)
    mid = theta - 0.5 * dtheta
    x = x0 + np.cumsum(step * np.cos(mid))
    y = y0 + np.cumsum(step * np.sin(mid))
    s = np.cumsum(step)
    return Path(s=s, x=x, y=y, theta=wrap_angle(theta), kappa=kappa)


def turn_pieces(deflection: float, radius: float, clothoid_length: float) -> list[tuple[float, float, float]]:
    """Curvature profile of a symmetric clothoid-arc-clothoid turn of the given deflection.

    The clothoids are shortened when the deflection is too small for them, so the
    turn is then two clothoids meeting at curvature ``1/radius``.
    """
    sign = 1.0 if deflection >= 0 else -1.0
    a = abs(deflection)
    k = sign / radius
    lc = min(clothoid_length, a * radius)  # each clothoid turns by lc / (2R)
    arc = radius * a - lc  # arc turns by a - lc / R
    return [(lc, 0.0, k), (max(arc, 0.0), k, k), (lc, k, 0.0)]


def turn_tangent_length(deflection: float, radius: float, clothoid_length: float) -> float:
    """Distance from the start of a symmetric turn to the vertex of its tangent lines."""
    if abs(deflection) < 1e-9:
        return 0.0
    p = integrate_curvature(0.0, 0.0, 0.0, turn_pieces(deflection, radius, clothoid_length))
    xe, ye, th = p.x[-1], p.y[-1], deflection
    return float(xe - ye * math.cos(th) / math.sin(th))


def rounded_polyline(points: list[tuple[float, float]], radii: list[float],
                     clothoid_ratio: float = 0.5) -> Path:
    """A G2 path along a polyline whose interior corners are rounded.

    Corner ``i`` (``points[i+1]``) gets a clothoid-arc-clothoid turn of radius
    ``radii[i]`` with clothoids of length ``clothoid_ratio * radius``.
    Raises ``ValueError`` when the turns do not fit on the segments.
    """
    pts = np.asarray(points, float)
    if len(radii) != len(pts) - 2:
        raise ValueError(f"need {len(pts) - 2} radii for {len(pts)} points, got {len(radii)}")
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    if np.any(seg_len < 1e-6):
        raise ValueError("polyline has repeated points")
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    defl = wrap_angle(np.diff(heading))
    if np.any(np.abs(defl) > math.radians(150)):
        raise ValueError("a corner turns by more than 150 degrees")
    tangents = [turn_tangent_length(d, r, clothoid_ratio * r) for d, r in zip(defl, radii)]
    used = np.zeros(len(seg_len))
    for i, t in enumerate(tangents):
        used[i] += t; used[i + 1] += t
    if np.any(used > seg_len + 1e-9):
        bad = int(np.argmax(used - seg_len))
        raise ValueError(f"corner radii too large for segment {bad} "
                         f"({used[bad]:.2f} m needed, {seg_len[bad]:.2f} m long)")
    pieces: list[tuple[float, float, float]] = []
    for i in range(len(seg_len)):
        before = tangents[i - 1] if i > 0 else 0.0
        after = tangents[i] if i < len(tangents) else 0.0
        pieces.append((seg_len[i] - before - after, 0.0, 0.0))
        if i < len(tangents):
            pieces.extend(turn_pieces(defl[i], radii[i], clothoid_ratio * radii[i]))
    return integrate_curvature(pts[0, 0], pts[0, 1], heading[0], pieces)


def connector(start: tuple[float, float, float], end: tuple[float, float, float],
              min_radius_m: float = 0.0) -> Path:
    """A tangent-continuous path from pose ``start`` to pose ``end`` (lanes through a junction).

    Straight when the poses are aligned, otherwise line-arc-line meeting at the
    vertex of the two tangent lines.
    """
    x0, y0, h0 = start
    x1, y1, h1 = end
    defl = float(wrap_angle(h1 - h0))
    if abs(defl) < 1e-3:
        return integrate_curvature(x0, y0, h0, [(math.hypot(x1 - x0, y1 - y0), 0.0, 0.0)])
    d0 = np.array([math.cos(h0), math.sin(h0)])
    d1 = np.array([math.cos(h1), math.sin(h1)])
    a = np.array([[d0[0], d1[0]], [d0[1], d1[1]]])
    t = np.linalg.solve(a, np.array([x1 - x0, y1 - y0]))
    l_in, l_out = float(t[0]), float(t[1])
    if l_in <= 0 or l_out <= 0:
        raise ValueError("junction lanes do not meet ahead of each other")
    tan_len = min(l_in, l_out)
    radius = tan_len / math.tan(abs(defl) / 2.0)
    if radius < min_radius_m:
        raise ValueError(f"junction turn radius {radius:.2f} m is below {min_radius_m:.2f} m")
    k = math.copysign(1.0 / radius, defl)
    pieces = [(l_in - tan_len, 0.0, 0.0), (radius * abs(defl), k, k), (l_out - tan_len, 0.0, 0.0)]
    return integrate_curvature(x0, y0, h0, pieces)
