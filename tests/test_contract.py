"""The observation contract and lane geometry are one definition that the twin and the car share."""

import math

import numpy as np
import pytest

from snowlane.contract import lane
from snowlane.contract import observation as oc
from snowlane.real.trackmap import TrackMap
from snowlane.sim.env import LaneKeepingEnv


def test_state_vector_order_bounds_and_kinematics():
    s = oc.state_vector(0.1, -0.2, 1.5, [0.01, 0.02, 0.03, 0.04])
    assert s.dtype == np.float32 and s.tolist() == pytest.approx([0.1, -0.2, 1.5, 0.01, 0.02, 0.03, 0.04])
    assert oc.kinematics(s).tolist() == pytest.approx([1.5, 0.1, -0.2])  # [v, d, phi]
    clipped = oc.state_vector(5.0, 10.0, -9.0, [9.0, 99.0, -99.0, 999.0])
    assert np.array_equal(clipped, [oc.STATE_HIGH[0], oc.STATE_HIGH[1], oc.STATE_LOW[2], oc.STATE_HIGH[3],
                                    oc.STATE_HIGH[4], oc.STATE_LOW[5], oc.STATE_HIGH[6]])
    assert [oc.STATE_NAMES[i] for i in oc.KINEMATICS_INDEX] == list(oc.KINEMATICS_NAMES)


def test_the_env_builds_its_observations_through_the_contract():
    env = LaneKeepingEnv(observation="state", town="maple", snow="none")
    obs, info = env.reset(seed=3)
    assert env.observation_space == oc.state_space()
    assert np.array_equal(obs, oc.state_vector(info["lateral_error_m"], info["heading_error_rad"], info["speed_mps"],
                                               env.coefficients()))
    env.close()
    env = LaneKeepingEnv(observation="image", town="maple", snow="none", width=32, height=32)
    obs, info = env.reset(seed=3)
    assert env.observation_space == oc.image_space(32, 32)
    assert obs["kinematics"].tolist() == pytest.approx([info["speed_mps"], info["lateral_error_m"],
                                                        info["heading_error_rad"]], abs=1e-6)
    env.close()


def test_route_and_track_map_fit_the_same_cubic_at_the_same_pose():
    env = LaneKeepingEnv(observation="state", town="birch", snow="none")
    env.reset(seed=11)
    route = env.route
    pts = route.path.points()
    track = TrackMap(pts, np.zeros(len(pts), bool))
    for s in (2.0, 7.5, 13.0):
        x, y, yaw = route.path.at(s)
        x, y, yaw = x + 0.03 * math.sin(yaw), y - 0.03 * math.cos(yaw), yaw + 0.05  # off the line, rotated
        k = route.project(x, y, yaw).index
        truth = route.centerline_coefficients(x, y, yaw, k)
        k_map, _, _ = track.project(x, y, yaw)
        assert k_map == k
        assert track.coefficients(x, y, yaw, k_map) == pytest.approx(truth, abs=1e-9)
    env.close()


def test_centerline_cubic_recovers_a_known_polynomial():
    xs = np.linspace(0.0, lane.LOOKAHEAD_M, lane.FIT_SAMPLES)
    c = [0.05, -0.1, 0.3, -0.05]
    ys = np.polynomial.polynomial.polyval(xs, c)
    yaw = 0.4  # the same curve seen from a rotated, shifted pose
    wx = 1.0 + xs * math.cos(yaw) - ys * math.sin(yaw)
    wy = 2.0 + xs * math.sin(yaw) + ys * math.cos(yaw)
    assert lane.centerline_cubic(wx, wy, 1.0, 2.0, yaw) == pytest.approx(c, abs=1e-9)
