"""A* global planning over a town's lane graph, and projection of poses onto a route."""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from snowlane.contract import lane
from snowlane.sim.geometry import Path, concatenate, wrap_angle
from snowlane.sim.town import Town


@dataclass(frozen=True)
class Projection:
    """A pose expressed against the route."""

    lateral_m: float
    """Signed distance of the pose from the centreline (m, + left of the route)."""
    heading_rad: float
    """Vehicle yaw minus route heading (rad, + rotated left)."""
    progress_m: float
    """Arc length of the closest centreline point (m)."""
    index: int
    """Index of the closest dense sample."""
    curvature: float
    """Route curvature at the closest point (1/m)."""


@dataclass
class Route:
    """A continuous lane centreline from a start to a goal, with what lies along it."""

    path: Path
    lanes: list[int]
    """Lane ids in driving order (connectors between them)."""
    marked: np.ndarray
    """Per dense sample: True on a lane (markings on both sides), False inside junctions."""
    _ahead: dict = field(default_factory=dict, repr=False)

    @property
    def length(self) -> float:
        return self.path.length

    def project(self, x: float, y: float, yaw: float, hint: int | None = None,
                window: int = 100) -> Projection:
        """Project a pose onto the route. ``hint`` (a previous index) makes it a local search."""
        p = self.path
        if hint is None:
            lo, hi = 0, len(p.s)
        else:
            lo, hi = max(hint - window // 5, 0), min(hint + window, len(p.s))
        dx = p.x[lo:hi] - x
        dy = p.y[lo:hi] - y
        i = lo + int(np.argmin(dx * dx + dy * dy))
        th = p.theta[i]
        c, s = math.cos(th), math.sin(th)
        ex, ey = x - p.x[i], y - p.y[i]
        along = ex * c + ey * s
        lateral = -ex * s + ey * c
        progress = float(np.clip(p.s[i] + along, 0.0, p.s[-1]))
        return Projection(float(lateral), float(wrap_angle(yaw - th)), progress, i, float(p.kappa[i]))

    def centerline_coefficients(self, x: float, y: float, yaw: float, index: int,
                                lookahead_m: float = lane.LOOKAHEAD_M, samples: int = lane.FIT_SAMPLES) -> np.ndarray:
        """Cubic ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3`` of the centreline in the vehicle frame.

        Least-squares fit (:func:`snowlane.contract.lane.centerline_cubic`) over ``samples`` points
        from the closest point to ``lookahead_m`` ahead (x forward, y left). Past the route's end the
        centreline is extended straight.
        """
        p = self.path
        key = (lookahead_m, samples)
        if key not in self._ahead:  # dense samples are evenly spaced: points ahead are index offsets
            step = p.s[-1] / max(len(p.s) - 1, 1)
            self._ahead[key] = (lane.lookahead_offsets(step, lookahead_m, samples), step)
        offsets, step = self._ahead[key]
        idx = index + offsets
        last = len(p.s) - 1
        if idx[-1] > last:  # straight extension past the goal
            over = np.maximum(idx - last, 0) * step
            idx = np.minimum(idx, last)
            px = p.x[idx] + over * math.cos(p.theta[-1])
            py = p.y[idx] + over * math.sin(p.theta[-1])
        else:
            px, py = p.x[idx], p.y[idx]
        return lane.centerline_cubic(px, py, x, y, yaw)

    def curvature_ahead(self, index: int, distance_m: float) -> float:
        """Largest |curvature| within ``distance_m`` ahead (1/m), signed."""
        p = self.path
        j = int(np.searchsorted(p.s, p.s[index] + distance_m))
        seg = p.kappa[index:max(j, index + 1)]
        return float(seg[np.argmax(np.abs(seg))])


def plan(town: Town, start_lane: int, start_s: float, goal_lane: int, goal_s: float) -> Route:
    """A* over the lane graph from a point on one lane to a point on another.

    Edge cost is driven length; the heuristic is the straight-line distance from a
    lane's end to the goal point (admissible, as no path is shorter).
    """
    lanes = {l.id: l for l in town.lanes}
    gx, gy, _ = lanes[goal_lane].path.at(goal_s)
    if start_lane == goal_lane and goal_s > start_s:
        return _assemble(town, [start_lane], [], start_s, goal_s)

    def h(lane_id: int) -> float:
        ex, ey, _ = lanes[lane_id].path.end
        return math.hypot(ex - gx, ey - gy)

    goal = -1  # search state for "on the goal lane, at goal_s"
    first = lanes[start_lane].path.length - start_s
    frontier = [(first + h(start_lane), first, start_lane)]
    best = {start_lane: first}
    parent: dict[int, tuple[int, object]] = {}
    while frontier:
        _, g, state = heapq.heappop(frontier)
        if state == goal:
            break
        if g > best.get(state, math.inf):
            continue
        for conn in town.successors(state):
            at_goal = conn.dst == goal_lane
            nxt = goal if at_goal else conn.dst
            cost = g + conn.path.length + (goal_s if at_goal else lanes[conn.dst].path.length)
            if cost < best.get(nxt, math.inf):
                best[nxt] = cost
                parent[nxt] = (state, conn)
                heapq.heappush(frontier, (cost + (0.0 if at_goal else h(nxt)), cost, nxt))
    if goal not in parent:
        raise ValueError(f"no route in town {town.name!r} from lane {start_lane} to lane {goal_lane}")
    order, conns, state = [goal_lane], [], goal
    while state != start_lane:
        state, conn = parent[state]
        conns.append(conn); order.append(state)
    order.reverse(); conns.reverse()
    return _assemble(town, order, conns, start_s, goal_s)


def _assemble(town: Town, order: list[int], conns: list, start_s: float, goal_s: float) -> Route:
    lanes = {l.id: l for l in town.lanes}
    pieces, marked = [], []
    for k, lane_id in enumerate(order):
        p = lanes[lane_id].path
        s0 = start_s if k == 0 else 0.0
        s1 = goal_s if k == len(order) - 1 else p.length
        seg = p.slice(s0, s1)
        pieces.append(seg); marked.append(np.ones(len(seg.s), bool))
        if k < len(conns):
            pieces.append(conns[k].path); marked.append(np.zeros(len(conns[k].path.s), bool))
    path = concatenate(pieces)
    mask = np.concatenate([m if i == 0 else m[1:] for i, m in enumerate(marked)])
    return Route(path, order, mask)


def random_route(town: Town, rng: np.random.Generator, min_length_m: float = 20.0,
                 attempts: int = 200) -> Route:
    """A random start and goal from ``rng``, joined by the A* route (at least ``min_length_m``)."""
    for _ in range(attempts):
        a, b = rng.integers(len(town.lanes), size=2)
        la, lb = town.lanes[int(a)], town.lanes[int(b)]
        sa = float(rng.uniform(0.1, 0.6) * la.path.length)
        sb = float(rng.uniform(0.4, 0.9) * lb.path.length)
        try:
            route = plan(town, la.id, sa, lb.id, sb)
        except ValueError:
            continue
        if route.length >= min_length_m:
            return route
    raise ValueError(f"town {town.name!r}: no route of at least {min_length_m} m found")
