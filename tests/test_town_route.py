import math

import numpy as np
import pytest

from snowlane.sim.car import CarParams
from snowlane.sim.route import plan, random_route
from snowlane.sim.town import TOWN_NAMES, load_town, town_spec


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_named_towns_build_with_junctions_and_curves(name):
    town = load_town(name)
    degrees = [town.node_degree(n) for n in range(len(town.spec.nodes))]
    assert all(d in (3, 4) for d in degrees)
    assert town.connectors and len(town.lanes) == 2 * len(town.spec.roads)
    curv = np.concatenate([l.path.kappa for l in town.lanes])
    assert np.abs(curv).max() > 0.3  # curves


def test_towns_together_have_3_and_4_way_junctions_and_several_radii():
    degrees, radii = set(), set()
    for name in TOWN_NAMES:
        spec = town_spec(name)
        degrees |= {load_town(name).node_degree(n) for n in range(len(spec.nodes))}
        radii |= {r for road in spec.roads for r in road.radii}
    assert degrees == {3, 4}
    assert len(radii) >= 4


def test_lane_width_is_about_twice_the_car():
    town = load_town("maple")
    assert 1.8 <= town.lane_width_m / CarParams().width_m <= 2.4


def test_random_towns_are_seeded():
    a, b, c = town_spec("random:5"), town_spec("random:5"), town_spec("random:6")
    assert a == b and a != c
    load_town("random:5")


def test_unknown_town_is_named_in_the_error():
    with pytest.raises(ValueError, match="unknown town 'oslo'"):
        town_spec("oslo")
    with pytest.raises(ValueError, match="integer"):
        town_spec("random:x")


def _dijkstra_length(town, start_lane, start_s, goal_lane, goal_s):
    import heapq

    lanes = {l.id: l for l in town.lanes}
    dist = {start_lane: lanes[start_lane].path.length - start_s}
    heap = [(dist[start_lane], start_lane)]
    best_goal = math.inf
    while heap:
        d, lane = heapq.heappop(heap)
        if d > dist.get(lane, math.inf):
            continue
        for c in town.successors(lane):
            if c.dst == goal_lane:
                best_goal = min(best_goal, d + c.path.length + goal_s)
            nd = d + c.path.length + lanes[c.dst].path.length
            if nd < dist.get(c.dst, math.inf):
                dist[c.dst] = nd
                heapq.heappush(heap, (nd, c.dst))
    return best_goal


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_a_star_finds_the_shortest_route(name, rng):
    town = load_town(name)
    for _ in range(10):
        a, b = (int(v) for v in rng.integers(len(town.lanes), size=2))
        if a == b:
            continue
        sa, sb = 0.5, 0.7
        route = plan(town, a, sa, b, sb)
        assert route.length == pytest.approx(_dijkstra_length(town, a, sa, b, sb), abs=0.02)


def test_route_is_continuous_and_turns_at_junctions(rng):
    town = load_town("maple")
    turned = False
    for _ in range(8):
        route = random_route(town, rng, min_length_m=20)
        gaps = np.hypot(np.diff(route.path.x), np.diff(route.path.y))
        assert gaps.max() < 0.011
        assert route.length >= 20
        assert (~route.marked).any()  # it passes junctions
        for i, lane in enumerate(route.lanes[:-1]):
            heads = [l.path.end[2] for l in town.lanes if l.id == lane]
            nxt = [l.path.start[2] for l in town.lanes if l.id == route.lanes[i + 1]]
            if abs(math.remainder(heads[0] - nxt[0], 2 * math.pi)) > 1.0:
                turned = True
    assert turned


def test_projection_signs_and_coefficients_on_a_straight():
    town = load_town("maple")
    lane = next(l for l in town.lanes if abs(l.path.kappa).max() < 1e-9 and l.path.length > 3)
    route = plan(town, lane.id, 0.2, lane.id, lane.path.length - 0.2)
    x, y, th = route.path.at(1.0)
    nx, ny = -math.sin(th), math.cos(th)
    left = route.project(x + 0.1 * nx, y + 0.1 * ny, th + 0.2)
    assert left.lateral_m == pytest.approx(0.1, abs=1e-6)
    assert left.heading_rad == pytest.approx(0.2, abs=1e-9)
    assert left.progress_m == pytest.approx(1.0, abs=0.01)
    right = route.project(x - 0.1 * nx, y - 0.1 * ny, th - 0.2)
    assert right.lateral_m == pytest.approx(-0.1, abs=1e-6) and right.heading_rad < 0
    c = route.centerline_coefficients(x + 0.1 * nx, y + 0.1 * ny, th, left.index)
    assert c == pytest.approx([-0.1, 0.0, 0.0, 0.0], abs=1e-6)  # centreline is 0.1 m to the right
    c = route.centerline_coefficients(x, y, th + 0.2, left.index)
    assert c[1] == pytest.approx(math.tan(-0.2), abs=1e-3)  # c1 = tan of the centreline heading


def test_coefficients_on_an_arc_give_half_the_curvature():
    route = random_route(load_town("birch"), np.random.default_rng(3), min_length_m=40)
    i = None
    # a sample at the start of a constant-curvature stretch of 0.3 m on a gentle arc
    k = route.path.kappa
    for j in np.argsort(-np.abs(k)):
        if j + 60 < len(k) and np.ptp(k[j:j + 60]) < 1e-9 and 0.2 < abs(k[j]) < 0.6:
            i = int(j)
            break
    x, y, th = route.path.x[i], route.path.y[i], route.path.theta[i]
    c = route.centerline_coefficients(x, y, th, i, lookahead_m=0.3)
    assert i is not None, "no gentle constant-curvature arc on the route"
    assert 2 * c[2] == pytest.approx(k[i], rel=0.03)
    assert abs(c[0]) < 1e-4 and abs(c[1]) < 1e-2
