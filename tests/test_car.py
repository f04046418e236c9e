import dataclasses
import math

import pytest

from snowlane.sim.car import CarParams
from snowlane.sim.world import FrictionPatch, PhysicsConfig, World


def _corner(mu: float, drive: str = "rear", speed_throttle: float = 0.6, steer: float = -1.0,
            physics: PhysicsConfig = PhysicsConfig()):
    """Accelerate straight for 2 s, then hold full left lock for 2 s; return the final state."""
    with World(physics, dataclasses.replace(CarParams(), drive=drive)) as w:
        w.configure_road(mu)
        st = w.reset_car(0, 0, 0)
        for _ in range(60):
            st = w.step(0.0, speed_throttle)
        for _ in range(60):
            st = w.step(steer, speed_throttle)
        return st


def _radius(st) -> float:
    return st.speed / max(abs(st.yaw_rate), 1e-6)


def test_fast_corner_holds_at_high_friction_and_slides_out_at_low():
    grip, ice = _corner(0.9), _corner(0.3)
    assert grip.speed > 1.5 and ice.speed > 1.5  # both take the corner fast
    bicycle = CarParams().wheelbase_m / math.tan(CarParams().max_steer_rad)
    assert _radius(grip) < 1.3 * bicycle  # holds the line (close to the geometric radius)
    assert _radius(ice) > 2.0 * bicycle  # slides wide
    assert abs(ice.yaw_rate) < 0.6 * abs(grip.yaw_rate)
    # lateral acceleration is bounded by friction: a = v * r <= mu * g (plus a margin)
    assert ice.speed * abs(ice.yaw_rate) < 0.3 * 9.81 * 1.15


def test_slow_turn_matches_the_bicycle_model():
    st = _corner(0.9, speed_throttle=0.15, steer=-0.5)
    delta = 0.5 * CarParams().max_steer_rad
    assert _radius(st) == pytest.approx(CarParams().wheelbase_m / math.tan(delta), rel=0.05)
    assert st.yaw_rate > 0  # steering -1 is full left: counter-clockwise


def test_locked_all_wheel_drive_understeers_compared_with_the_open_differential():
    rear = _corner(0.9, "rear", speed_throttle=0.3, steer=-0.5)
    locked = _corner(0.9, "all", speed_throttle=0.3, steer=-0.5)
    assert _radius(locked) > 1.1 * _radius(rear)


def test_negative_throttle_brakes_when_moving_and_reverses_when_stopped():
    with World() as w:
        w.configure_road(0.6)
        st = w.reset_car(0, 0, 0)
        for _ in range(45):
            st = w.step(0.0, 0.5)
        moving = st.vx
        for _ in range(10):
            st = w.step(0.0, -1.0)
        assert st.vx < 0.5 * moving and st.vx >= -0.05  # braked, not reversing yet
        for _ in range(60):
            st = w.step(0.0, -1.0)
        assert st.vx < -0.2  # stopped, then reversed


def test_an_episode_that_ended_braking_leaves_no_brake_on_the_next():
    """restoreState restores the bodies, not the joints' motors: a brake held at the end of one episode once
    stayed on through the next (a HIL car at full throttle crawled at 0.5 m/s for 13 episodes)."""
    def drive(w, restore=True):
        if restore:
            w.restore()
        st = w.reset_car(0, 0, 0)
        for _ in range(60):
            st = w.step(0.0, 1.0)
        return st

    with World() as w:
        w.configure_road(0.6)
        fresh = drive(w)
        for _ in range(5):
            w.step(0.3, -1.0)  # braking when the episode ends
        again = drive(w)
        for _ in range(5):
            w.step(0.3, -1.0)
        put_back = drive(w, restore=False)  # a replay's start mid-session: no brake either
    assert fresh.vx > 2.0
    assert again == fresh  # bit for bit: nothing of the brake is left
    assert put_back.vx == pytest.approx(fresh.vx, rel=0.02)


def test_low_friction_patch_lowers_the_grip_under_the_wheels():
    with World() as w:
        w.configure_road(0.6, [FrictionPatch(1.0, 0.0, 0.3, 0.1, "oil")])
        w.reset_car(0, 0, 0)
        seen = []
        for _ in range(90):
            w.step(0.0, 0.3)
            seen.append(float(w.wheel_mu.min()))
        assert min(seen) == pytest.approx(0.1) and seen[0] == pytest.approx(0.6)


def test_time_steps_must_divide():
    assert PhysicsConfig(1 / 90, 1 / 30).substeps() == 3
    with pytest.raises(ValueError, match="whole multiple"):
        PhysicsConfig(1 / 100, 1 / 30).substeps()
    with pytest.raises(ValueError, match="positive"):
        PhysicsConfig(0.0, 1 / 30).substeps()
    with pytest.raises(ValueError, match="friction"):
        with World() as w:
            w.configure_road(-0.5)
