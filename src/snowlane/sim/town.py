"""Road networks: named and seeded random towns, their lanes and junction connectors.

A town is a set of junction nodes joined by two-lane roads (one lane each way,
right-hand traffic). Each road is a polyline whose interior corners are rounded with
clothoid-arc-clothoid turns, so towns have straights, curves of several radii and
S-bends. Junctions have three or four arms; lanes through a junction are connectors
(straight, or line-arc-line for turns). Dimensions are at the JetRacer's 1:10 scale:
a 0.40 m lane holds the 0.19 m car as a 3.5 m lane holds a 1.8 m car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from snowlane.sim.geometry import Path, connector, rounded_polyline

TOWN_NAMES = ("maple", "birch", "cedar", "alder")
MIN_TURN_RADIUS_M = 0.75
"""Tightest junction turn in the lane graph (m); the car's own limit is ~0.59 m."""
"""The four fixed towns (the paper uses four CARLA towns)."""


@dataclass(frozen=True)
class RoadSpec:
    """One road between two junction nodes, through optional corner waypoints."""

    a: int
    b: int
    via: tuple[tuple[float, float], ...] = ()
    radii: tuple[float, ...] = ()
    """Corner radius at each ``via`` point (m)."""


@dataclass(frozen=True)
class TownSpec:
    name: str
    nodes: tuple[tuple[float, float], ...]
    roads: tuple[RoadSpec, ...]
    lane_width_m: float = 0.40
    """Width of one lane (m); the road holds two."""


@dataclass
class Lane:
    """One direction of one road."""

    id: int
    road: int
    start_node: int
    end_node: int
    path: Path
    """Lane centreline in the direction of travel."""


@dataclass
class Connector:
    """A lane-to-lane path through a junction."""

    src: int
    dst: int
    node: int
    path: Path


@dataclass
class Town:
    spec: TownSpec
    road_paths: list[Path]
    """Road centrelines (between the two lanes), from node a to node b."""
    lanes: list[Lane]
    connectors: list[Connector]
    junction_radius_m: float
    bounds: tuple[float, float, float, float] = field(default=(0, 0, 0, 0))
    """(xmin, ymin, xmax, ymax) of the drawn area (m)."""

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def lane_width_m(self) -> float:
        return self.spec.lane_width_m

    def successors(self, lane_id: int) -> list[Connector]:
        return [c for c in self.connectors if c.src == lane_id]

    def node_degree(self, node: int) -> int:
        return sum(1 for r in self.spec.roads for n in (r.a, r.b) if n == node)

    def in_junction(self, xy, margin_m: float = 0.0) -> np.ndarray:
        """Per point of ``xy`` (N, 2): within ``junction_radius_m + margin_m`` of a junction node."""
        xy = np.atleast_2d(np.asarray(xy, float))
        nodes = np.asarray(self.spec.nodes, float)
        dist = np.hypot(xy[:, None, 0] - nodes[None, :, 0], xy[:, None, 1] - nodes[None, :, 1]).min(axis=1)
        return dist < self.junction_radius_m + margin_m


def _named_specs() -> dict[str, TownSpec]:
    r = RoadSpec
    maple = TownSpec(  # 3x3 grid, rounded outer corners of four radii, a 4-way centre
        "maple",
        nodes=((6, 0), (12, 6), (6, 12), (0, 6), (6, 6)),
        roads=(r(0, 1, ((12, 0),), (1.0,)), r(1, 2, ((12, 12),), (2.0,)),
               r(2, 3, ((0, 12),), (3.0,)), r(3, 0, ((0, 0),), (1.5,)),
               r(0, 4), r(4, 2), r(3, 4), r(4, 1)))
    birch = TownSpec(  # a wavy loop with four T-junctions and two roads crossing at 48 degrees
        "birch",
        nodes=((7, 5), (0, 5), (14, 5), (4.5, 0), (9.5, 10)),
        roads=(r(1, 3, ((0, 0),), (2.5,)),
               r(3, 2, ((9, 0.8), (14, 0)), (3.0, 2.0)),
               r(2, 4, ((14, 10),), (2.0,)),
               r(4, 1, ((4, 11.5), (0, 10)), (3.0, 2.5)),
               r(1, 0), r(0, 2),
               r(3, 0, ((4.5, 2.2),), (1.5,)), r(0, 4, ((9.5, 7.8),), (1.5,))))
    cedar = TownSpec(  # a winding mountain loop of tight and wide bends, split by a chord
        "cedar",
        nodes=((8, 0), (8, 9)),
        roads=(r(0, 1, ((5.5, -2), (1, -2), (-1, 5), (3, 7), (3.5, 11)), (1.2, 2.0, 1.5, 1.0, 1.2)),
               r(0, 1, ((11, 1.5), (13.5, -1.5), (17, 1), (17, 6), (13, 7), (12.5, 11)),
                 (1.0, 1.0, 1.5, 1.2, 1.0, 1.2)),
               r(0, 1)))
    alder = TownSpec(  # 2x3 blocks with T-junctions, one missing link and a curved bypass
        "alder",
        nodes=((0, 0), (6, 0), (12, 0), (0, 6), (6, 6), (12, 6)),
        roads=(r(0, 1), r(1, 2), r(3, 4), r(4, 5),
               r(0, 3, ((-2.5, 3),), (2.5,)), r(1, 4), r(2, 5, ((14.0, 3),), (2.5,)),
               r(3, 5, ((0, 11), (12, 11)), (2.0, 2.0)),
               r(0, 2, ((0, -4), (12, -4)), (1.2, 1.8))))
    return {t.name: t for t in (maple, birch, cedar, alder)}


def random_spec(seed: int) -> TownSpec:
    """A seeded random town: a jittered grid with links removed and curved roads."""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        nx, ny = int(rng.integers(3, 5)), int(rng.integers(2, 4))
        spacing = float(rng.uniform(5.0, 7.0))
        pos = {(i, j): (i * spacing + rng.uniform(-0.6, 0.6), j * spacing + rng.uniform(-0.6, 0.6))
               for i in range(nx) for j in range(ny)}
        edges = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)]
        edges += [((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)]
        keep = [e for e in edges if rng.random() > 0.2]
        spec = _grid_to_spec(f"random:{seed}", pos, keep, rng)
        if spec is None:
            continue
        try:
            build_town(spec)
        except ValueError:
            continue
        return spec
    raise ValueError(f"could not generate a valid random town for seed {seed}")


def _grid_to_spec(name, pos, edges, rng) -> TownSpec | None:
    """Turn grid edges into roads: degree-2 nodes become rounded corners, dead ends go."""
    edges = list(edges)
    while True:  # prune dead ends
        deg: dict = {}
        for a, b in edges:
            deg[a] = deg.get(a, 0) + 1; deg[b] = deg.get(b, 0) + 1
        dead = {n for n, d in deg.items() if d == 1}
        if not dead:
            break
        edges = [e for e in edges if e[0] not in dead and e[1] not in dead]
    junctions = sorted(n for n, d in deg.items() if d >= 3)
    if len(junctions) < 2:
        return None
    index = {n: k for k, n in enumerate(junctions)}
    adj: dict = {}
    for a, b in edges:
        adj.setdefault(a, []).append(b); adj.setdefault(b, []).append(a)
    used = set()
    roads = []
    for j in junctions:
        for nb in adj[j]:
            if (j, nb) in used:
                continue
            chain, prev, cur = [], j, nb
            used.add((j, nb))
            while cur not in index:  # walk through corner nodes
                chain.append(cur)
                nxt = [n for n in adj[cur] if n != prev][0]
                used.add((cur, nxt)); prev, cur = cur, nxt
            used.add((cur, prev))
            via = [pos[c] for c in chain]
            radii = [float(rng.choice([1.0, 1.5, 2.0, 3.0])) for _ in chain]
            if not via and rng.random() < 0.4:  # S-bend on some straight links
                (x0, y0), (x1, y1) = pos[j], pos[cur]
                dx, dy = x1 - x0, y1 - y0
                n = math.hypot(dx, dy)
                off = float(rng.uniform(0.6, 1.2)) * (1 if rng.random() < 0.5 else -1)
                nxv, nyv = -dy / n * off, dx / n * off
                via = [(x0 + 0.35 * dx + nxv, y0 + 0.35 * dy + nyv),
                       (x0 + 0.65 * dx + nxv, y0 + 0.65 * dy + nyv)]
                radii = [2.5, 2.5]
            if index[j] == index[cur] and not via:
                continue
            roads.append(RoadSpec(index[j], index[cur], tuple(map(tuple, via)), tuple(radii)))
    nodes = tuple(tuple(map(float, pos[n])) for n in junctions)
    return TownSpec(name, nodes, tuple(roads))


def town_spec(name: str) -> TownSpec:
    """The spec of a named town or of ``random:<seed>``."""
    specs = _named_specs()
    if name in specs:
        return specs[name]
    if name.startswith("random:"):
        try:
            seed = int(name.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"town {name!r}: the seed after 'random:' must be an integer") from None
        return random_spec(seed)
    raise ValueError(f"unknown town {name!r}: choose one of {', '.join(TOWN_NAMES)} or 'random:<seed>'")


@lru_cache(maxsize=16)
def load_town(name: str) -> Town:
    """Build (and cache) a town by name."""
    return build_town(town_spec(name))


def build_town(spec: TownSpec) -> Town:
    """Lay out roads, lanes and junction connectors; check that roads do not overlap."""
    w = spec.lane_width_m
    r_junction = 2.6 * w  # a road stops this far from its junction's centre (room for turns)
    nodes = np.asarray(spec.nodes, float)
    road_paths, lanes = [], []
    for k, road in enumerate(spec.roads):
        pa, pb = nodes[road.a], nodes[road.b]
        pts = [tuple(pa)] + [tuple(v) for v in road.via] + [tuple(pb)]
        first = np.subtract(pts[1], pts[0]); last = np.subtract(pts[-1], pts[-2])
        pts[0] = tuple(pa + r_junction * first / np.linalg.norm(first))
        pts[-1] = tuple(pb - r_junction * last / np.linalg.norm(last))
        try:
            path = rounded_polyline(pts, list(road.radii))
        except ValueError as e:
            raise ValueError(f"town {spec.name!r} road {k}: {e}") from None
        road_paths.append(path)
        lanes.append(Lane(2 * k, k, road.a, road.b, path.offset(-w / 2)))
        lanes.append(Lane(2 * k + 1, k, road.b, road.a, path.reversed().offset(-w / 2)))
    _check_clearance(spec, road_paths, r_junction)
    connectors = []
    for src in lanes:
        for dst in lanes:
            if dst.start_node != src.end_node or dst.road == src.road:
                continue
            try:
                path = connector(src.path.end, dst.path.start, min_radius_m=MIN_TURN_RADIUS_M)
            except (ValueError, np.linalg.LinAlgError):
                continue  # a turn the car cannot make: not part of the lane graph
            connectors.append(Connector(src.id, dst.id, src.end_node, path))
    _check_connected(spec, lanes, connectors)
    allp = np.concatenate([p.points() for p in road_paths] + [nodes])
    margin = 2.0
    bounds = (float(allp[:, 0].min() - margin), float(allp[:, 1].min() - margin),
              float(allp[:, 0].max() + margin), float(allp[:, 1].max() + margin))
    return Town(spec, road_paths, lanes, connectors, r_junction, bounds)


def _check_connected(spec: TownSpec, lanes: list[Lane], connectors: list[Connector]) -> None:
    """Every lane must reach every other (the lane graph is strongly connected)."""
    fwd: dict[int, set[int]] = {l.id: set() for l in lanes}
    back: dict[int, set[int]] = {l.id: set() for l in lanes}
    for c in connectors:
        fwd[c.src].add(c.dst)
        back[c.dst].add(c.src)
    for graph in (fwd, back):
        seen, todo = {lanes[0].id}, [lanes[0].id]
        while todo:
            for n in graph[todo.pop()] - seen:
                seen.add(n)
                todo.append(n)
        if len(seen) != len(lanes):
            cut = sorted(set(fwd) - seen)
            raise ValueError(f"town {spec.name!r}: lanes {cut} are cut off (the lane graph is not "
                             f"strongly connected; junction turns may be too tight)")


def _check_clearance(spec: TownSpec, paths: list[Path], r_junction: float) -> None:
    """Roads must keep a full road width apart except near their shared junctions."""
    w = spec.lane_width_m
    nodes = np.asarray(spec.nodes, float)
    pts = [p.points()[::10] for p in paths]
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            d = np.hypot(*(pts[i][:, None, :] - pts[j][None, :, :]).transpose(2, 0, 1))
            close = d < 2.2 * w
            if not close.any():
                continue
            ii, _ = np.nonzero(close)
            shared = {spec.roads[i].a, spec.roads[i].b} & {spec.roads[j].a, spec.roads[j].b}
            near_node = np.zeros(len(ii), bool)
            for n in shared:
                near_node |= np.hypot(*(pts[i][ii] - nodes[n]).T) < r_junction + 5.0 * w
            if not near_node.all():
                raise ValueError(f"town {spec.name!r}: roads {i} and {j} come closer than a road width")
