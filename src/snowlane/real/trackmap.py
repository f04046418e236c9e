"""The known track map on the car: the route's centreline, where the junctions are, and map-aided inputs.

A camera cannot tell which way a route turns at a junction (the markings run straight on), and on a
sharp curve the road leaves its view, so there the stack takes d, phi and c0..c3 from the T265 pose
against this map. T265 drift
(~1 % of distance) would ruin that, so outside junctions the map pose is corrected by the
perception across the road (the difference between the map's and the DCNN's d and phi pulls a
drift offset toward zero, like a lane-marking-aided localiser) and, along the road, by
:class:`AlongTrack`, which dead-reckons the position from the T265's velocity, not its drifting
position. The T265 frame starts aligned with the map (the car starts at a known spot; the twin
emits it so).
"""

from __future__ import annotations

import math

import numpy as np

from snowlane.contract import lane


class TrackMap:
    def __init__(self, xy: np.ndarray, junction: np.ndarray):
        xy = np.asarray(xy, float)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
            raise ValueError(f"a track map needs >= 2 finite (x, y) points, got shape {xy.shape}")
        self.xy = xy
        self.junction = np.asarray(junction, bool)
        d = np.diff(xy, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.theta = np.arctan2(np.r_[d[:, 1], d[-1, 1]], np.r_[d[:, 0], d[-1, 0]])
        self.step = float(self.s[-1] / max(len(xy) - 1, 1))
        self.index = 0
        turn = np.diff(np.unwrap(self.theta))  # curvature, averaged over ~0.2 m (a polyline's is spiky)
        k = np.r_[turn, 0.0] / np.maximum(np.r_[seg, seg[-1]], 1e-9)
        w = max(1, int(round(0.2 / max(self.step, 1e-6))))
        self.kappa = np.convolve(k, np.ones(w) / w, mode="same")

    def project(self, x: float, y: float, yaw: float, window_m: float = 1.0) -> tuple[int, float, float]:
        """(index, d, phi) of the closest map point near the last one: d > 0 left of the line."""
        w = max(2, int(window_m / max(self.step, 1e-6)))
        lo, hi = max(0, self.index - w), min(len(self.xy), self.index + 3 * w)
        dd = np.hypot(self.xy[lo:hi, 0] - x, self.xy[lo:hi, 1] - y)
        k = lo + int(np.argmin(dd))
        if dd.min() > 0.5:  # lost (a new map, a jump): search everywhere
            dd = np.hypot(self.xy[:, 0] - x, self.xy[:, 1] - y)
            k = int(np.argmin(dd))
        self.index = k
        th = self.theta[k]
        d = -(x - self.xy[k, 0]) * math.sin(th) + (y - self.xy[k, 1]) * math.cos(th)
        return k, float(d), math.remainder(yaw - th, math.tau)

    def coefficients(self, x: float, y: float, yaw: float, index: int, lookahead_m: float = lane.LOOKAHEAD_M,
                     samples: int = lane.FIT_SAMPLES) -> np.ndarray:
        """The vehicle-frame cubic of the map's centreline ahead (as the twin's truth and the DCNN's labels)."""
        idx = np.minimum(index + lane.lookahead_offsets(self.step, lookahead_m, samples), len(self.xy) - 1)
        return lane.centerline_cubic(self.xy[idx, 0], self.xy[idx, 1], x, y, yaw)

    def _window(self, index: int) -> slice:
        lo = max(0, index - int(lane.JUNCTION_BEHIND_M / self.step))
        return slice(lo, min(len(self.xy), index + int(lane.JUNCTION_AHEAD_M / self.step) + 1))

    def junction_ahead(self, index: int) -> bool:
        """Whether the map marks a junction within the contract's window around ``index``."""
        return bool(self.junction[self._window(index)].any())

    def sharp_curve_ahead(self, index: int, kappa: float) -> bool:
        """Whether the route curves at ``kappa`` (1/m) or tighter within the same window (0: never)."""
        return kappa > 0 and bool(np.abs(self.kappa[self._window(index)]).max() >= kappa)


class AlongTrack:
    """Where the car is along the route: the arc length s of its dead-reckoned position on the map.

    T265 drift (~1 % of distance) is not observable from lane markings along a straight road, and at a
    junction 20 cm of it is a turn taken at the wrong place. The T265's velocity is not its position's
    derivative: its error is white noise, while the position drifts (the T265 emulator's model; on a
    real T265 measure both before relying on it). So the position is dead-reckoned from the velocity
    (trapezoidal between samples, so a gap in the T265's output is bridged), starting where the route
    starts, and projected on the map for s.
    """

    def __init__(self, track: TrackMap):
        self.map = track
        self.xy: np.ndarray | None = None
        self.s: float | None = None
        self.index = 0
        self.last: tuple[float, float, float] | None = None  # stamp, vx, vy

    def start(self, x: float, y: float) -> None:
        self.xy = np.array([x, y], float)
        self._project(everywhere=True)

    def _project(self, everywhere: bool = False) -> None:
        m = self.map
        w = max(2, int(0.5 / max(m.step, 1e-6)))
        lo, hi = (0, len(m.xy)) if everywhere else (max(0, self.index - w), min(len(m.xy), self.index + 3 * w))
        dd = np.hypot(m.xy[lo:hi, 0] - self.xy[0], m.xy[lo:hi, 1] - self.xy[1])
        if not everywhere and dd.min() > 0.5:  # lost: search the whole route
            return self._project(everywhere=True)
        k = lo + int(np.argmin(dd))
        self.index, self.s = k, float(m.s[k])

    def predicted(self, stamp_s: float | None, speed: float | None, yaw: float) -> np.ndarray:
        """The position at ``stamp_s``: the last sample's, carried on trapezoidally between its velocity and
        ``speed`` along ``yaw`` (the filter's estimate now), without folding it in (the next sample does).
        Without a stamp or a speed: the last sample's."""
        if stamp_s is None or speed is None or self.last is None or not 0 < stamp_s - self.last[0] < 1.0:
            return self.xy
        dt = stamp_s - self.last[0]
        return self.xy + 0.5 * dt * np.array([self.last[1] + speed * math.cos(yaw), self.last[2] + speed * math.sin(yaw)])

    def advance(self, stamp_s: float, vx: float, vy: float) -> None:
        """Fold in one T265 sample's world-frame velocity."""
        if self.xy is None:
            return
        if self.last is not None:
            dt = stamp_s - self.last[0]
            if 0 < dt < 1.0:  # longer silences (or a clock jump) are not bridged
                self.xy += 0.5 * dt * np.array([self.last[1] + vx, self.last[2] + vy])
                self._project()
        self.last = (stamp_s, vx, vy)


class MapAidedInputs:
    """Perception on roads, the map inside junctions and on sharp curves, and wherever the perception disagrees
    with the map for a moment (a refused perception: it lost the road or saw another one). The car's place on
    the map is :class:`AlongTrack`'s dead-reckoned position, pulled slowly across the road toward the perceived
    lateral offset where the perception is used (``across_gain`` a frame); the heading is the T265's, its drift
    pulled out by the perceived heading there. ``along_track=False``: the T265 position, its drift pulled out
    across the road only (the earlier design). :meth:`speed_limit` serves the car's curve speed limit."""

    def __init__(self, gain: float = 0.15, along_track: bool = True, across_gain: float = 0.02,
                 gate_d_m: float = 0.08, gate_phi_rad: float = 0.15, gate_max_frames: int = 45,
                 curve_kappa: float = 0.7):
        self.map: TrackMap | None = None
        self.curve_kappa = curve_kappa
        """Curves this sharp (1/m; 0.7: radius 1.4 m) are steered on the map like junctions: the DCNN's heading
        error grows with curvature (p50 0.02 rad on straights, 0.05-0.1 rad at 0.8-1.5 1/m, where the road
        leaves the camera's view), and pulling the map's heading toward it there would teach the map the error."""
        self.gate_d_m, self.gate_phi_rad, self.gate_max_frames = gate_d_m, gate_phi_rad, gate_max_frames
        """Outside junctions, a perceived d or phi this far from the map's is taken for a perception failure (the
        camera lost the road on a tight curve, or saw another one): the map's inputs are used and nothing is
        pulled, for at most ``gate_max_frames`` in a row; then the map pose is re-anchored on the perception."""
        self.gated = 0
        """Frames in a row the perception was refused."""
        self.refused = 0
        """Frames the perception was refused (all routes)."""
        self.reanchored = 0
        self.gain = gain
        self.offset = np.zeros(3)  # dx, dy, dyaw from the T265 frame to the map
        self.across_gain = across_gain
        """Per-frame pull of the dead-reckoned position toward the perceived lateral offset (0: none)."""
        self.across = np.zeros(2)
        self.used_map = 0
        self.frames = 0
        self.at_junction = False
        """Whether the last frame's place is within a junction's window (the map steers there, and the
        identification signal is off)."""
        self.along_track = along_track
        self.along: AlongTrack | None = None

    def set_map(self, track: TrackMap) -> None:
        self.map = track
        self.offset[:] = 0.0
        self.across[:] = 0.0
        self.gated = 0
        self.along = AlongTrack(track) if self.along_track and track is not None else None

    def odometry(self, stamp_s: float, x: float, y: float, vx: float, vy: float) -> None:
        """Each T265 sample: the along-track integration (the first sample of a route starts it)."""
        if self.along is None:
            return
        if self.along.s is None:
            self.along.start(x + self.offset[0], y + self.offset[1])
        self.along.advance(stamp_s, vx, vy)

    def _position(self, x: float, y: float, t265_yaw: float, stamp_s: float | None,
                  speed: float | None) -> tuple[float, float]:
        """The car's map position: the dead-reckoned one when there is one (plus the perception's slow pull
        across the road, ``self.across``), carried from the last T265 sample to the frame's stamp at the
        estimated speed and heading; else the drift-corrected T265 position."""
        if self.along is None or self.along.xy is None:
            return x, y
        px, py = self.along.predicted(stamp_s, speed, t265_yaw)
        return px + self.across[0], py + self.across[1]

    def _from_map(self, x: float, y: float, yaw: float, k: int, d_m: float, phi_m: float) -> tuple:
        self.used_map += 1
        return d_m, phi_m, self.map.coefficients(x, y, yaw, k), True

    def __call__(self, pose: tuple[float, float, float], perceived_d: float, perceived_phi: float,
                 perceived_c: np.ndarray, stamp_s: float | None = None,
                 speed: float | None = None) -> tuple[float, float, np.ndarray, bool]:
        """(d, phi, c0..c3, from_map). ``pose`` is the filter's at the frame's ``stamp_s``; with the stamp and
        the speed, the along-track position is carried to it over the time since the last T265 sample (a
        T265 gap of 0.1-0.3 s at 1 m/s would otherwise leave the car 10-30 cm behind itself on the map)."""
        self.frames += 1
        self.at_junction = False
        if self.map is None:
            return perceived_d, perceived_phi, perceived_c, False
        x, y, yaw = pose[0] + self.offset[0], pose[1] + self.offset[1], pose[2] + self.offset[2]
        x, y = self._position(x, y, pose[2], stamp_s, speed)  # (the T265's own heading, as its velocities)
        k, d_m, phi_m = self.map.project(x, y, yaw)
        self.at_junction = self.map.junction_ahead(k)
        if self.at_junction or self.map.sharp_curve_ahead(k, self.curve_kappa):
            return self._from_map(x, y, yaw, k, d_m, phi_m)
        th = self.map.theta[k]
        e_d, e_phi = d_m - perceived_d, math.remainder(phi_m - perceived_phi, math.tau)
        if abs(e_d) > self.gate_d_m or abs(e_phi) > self.gate_phi_rad:
            if self.gated < self.gate_max_frames:  # the perception disagrees with the map: steer on the map
                self.gated += 1
                self.refused += 1
                return self._from_map(x, y, yaw, k, d_m, phi_m)
            self.reanchored += 1  # they disagreed too long for a perception failure: the map pose was wrong
            self._pull(th, e_d, e_phi, 1.0, 1.0)
            self.gated = 0
            return perceived_d, perceived_phi, perceived_c, False
        self.gated = 0
        self._pull(th, e_d, e_phi, None, self.gain)
        return perceived_d, perceived_phi, perceived_c, False

    def speed_limit(self, lat_accel: float, ahead_m: float = 1.0) -> float:
        """The speed (m/s) at which the sharpest curve within ``ahead_m`` of the car's last place on the map
        takes ``lat_accel`` (m/s^2); infinite without a map or on a straight."""
        if self.map is None:
            return math.inf
        m = self.map
        kappa = float(np.abs(m.kappa[m.index: m.index + int(ahead_m / m.step) + 1]).max())
        return math.sqrt(lat_accel / kappa) if kappa > 1e-6 else math.inf

    def _pull(self, th: float, e_d: float, e_phi: float, across_gain: float | None, heading_gain: float) -> None:
        """Move the map pose toward the perception: across the road by ``e_d`` times the gain (None: the
        configured one), the heading by ``e_phi`` times ``heading_gain``."""
        pull = self.across if self.along is not None and self.along.xy is not None else self.offset
        gain = across_gain if across_gain is not None else self.across_gain if pull is self.across else self.gain
        pull[0] += gain * e_d * math.sin(th)  # move the map pose along the normal toward the lane
        pull[1] -= gain * e_d * math.cos(th)
        self.offset[2] -= heading_gain * e_phi
