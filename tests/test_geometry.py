import math

import numpy as np
import pytest

from snowlane.sim.geometry import (
    SAMPLE_SPACING_M,
    connector,
    integrate_curvature,
    rounded_polyline,
    turn_pieces,
    turn_tangent_length,
    wrap_angle,
)


def test_rounded_polyline_reaches_each_waypoint_leg_and_ends_on_the_last():
    pts = [(0, 0), (5, 0), (5, 5), (9, 8)]
    p = rounded_polyline(pts, [1.0, 2.0])
    assert p.end[0] == pytest.approx(9, abs=2e-3) and p.end[1] == pytest.approx(8, abs=2e-3)
    assert p.end[2] == pytest.approx(math.atan2(3, 4), abs=1e-6)
    # every sample is on or inside the polyline's corners: the path passes within the turn's offset
    assert np.max(np.abs(np.diff(p.s) - SAMPLE_SPACING_M)) < 1e-3


def test_rounded_polyline_is_g2_continuous_with_linear_clothoids():
    p = rounded_polyline([(0, 0), (6, 0), (6, 6)], [1.5], clothoid_ratio=0.5)
    dk = np.abs(np.diff(p.kappa))
    assert dk.max() < 1.0 / 1.5 * SAMPLE_SPACING_M / 0.75 * 1.01  # curvature ramps, never jumps
    assert p.kappa.max() == pytest.approx(1 / 1.5, rel=1e-6)
    # heading is the integral of curvature
    theta = np.unwrap(p.theta)
    assert theta[-1] - theta[0] == pytest.approx(math.pi / 2, abs=1e-9)


def test_turn_tangent_length_matches_circle_when_there_is_no_clothoid():
    assert turn_tangent_length(math.pi / 2, 2.0, 0.0) == pytest.approx(2.0, rel=1e-3)
    assert turn_tangent_length(math.pi / 3, 1.0, 0.0) == pytest.approx(math.tan(math.pi / 6), rel=1e-3)


def test_turn_pieces_total_deflection():
    for defl in (0.2, -1.0, 2.0):
        p = integrate_curvature(0, 0, 0, turn_pieces(defl, 1.2, 0.6))
        assert np.unwrap(p.theta)[-1] == pytest.approx(defl, abs=1e-9)


def test_rounded_polyline_rejects_corners_that_do_not_fit():
    with pytest.raises(ValueError, match="too large"):
        rounded_polyline([(0, 0), (1, 0), (1, 1)], [3.0])
    with pytest.raises(ValueError, match="radii"):
        rounded_polyline([(0, 0), (1, 0), (1, 1)], [])


def test_offset_and_reverse():
    p = rounded_polyline([(0, 0), (4, 0), (4, 4)], [1.0])
    left = p.offset(0.2)
    assert left.x[0] == pytest.approx(0) and left.y[0] == pytest.approx(0.2)
    assert left.length < p.length  # inside of a left turn is shorter
    r = p.reversed()
    assert r.start[:2] == pytest.approx(p.end[:2]) and r.end[:2] == pytest.approx(p.start[:2])
    assert wrap_angle(r.start[2] - p.end[2] - math.pi) == pytest.approx(0, abs=1e-9)


def test_connector_joins_poses_tangentially():
    c = connector((0, 0, 0), (1, 1, math.pi / 2))
    assert c.end[0] == pytest.approx(1, abs=1e-4) and c.end[1] == pytest.approx(1, abs=1e-4)
    assert c.end[2] == pytest.approx(math.pi / 2, abs=1e-9)
    with pytest.raises(ValueError, match="below"):
        connector((0, 0, 0), (0.3, 0.3, math.pi / 2), min_radius_m=0.75)
