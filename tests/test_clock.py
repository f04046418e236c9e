"""The real-time twin's clock on a fake wall clock: a stall of the twin slips the clock, it is not caught up in a
burst of frames the car could not answer."""

import pytest

from snowlane.hil import clock as clock_mod
from snowlane.hil.clock import RealtimeClock

DT = 1.0 / 30.0


class FakeWall:
    """time.monotonic for the clock module; waiting on the inbox advances it."""

    def __init__(self):
        self.now = 100.0

    def monotonic(self) -> float:
        return self.now


class FakeInbox:
    def __init__(self, wall: FakeWall):
        wall_ = wall

        class Cond:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                return False

            def wait(self, timeout):
                wall_.now += timeout

        self.cond = Cond()

    def take(self):
        return (0.0, 0.0)


def _run(monkeypatch, slip: bool, stall_before: int, stall_s: float, steps: int = 12) -> tuple[list[float], RealtimeClock]:
    """The wall time at which each period's wait returned, with the twin stalled ``stall_s`` before one period."""
    wall = FakeWall()
    monkeypatch.setattr(clock_mod, "time", wall)
    clock, inbox, returned = RealtimeClock(wall.now, slip=slip), FakeInbox(wall), []
    for k in range(steps):
        if k == stall_before:
            wall.now += stall_s  # a slow render, a physics step, the hypervisor took the CPU
        clock.wait(inbox, k, k, DT)
        returned.append(wall.now)
    return returned, clock


def test_an_on_time_twin_steps_once_a_period_and_never_slips(monkeypatch):
    returned, clock = _run(monkeypatch, True, stall_before=-1, stall_s=0.0)
    assert [b - a for a, b in zip(returned, returned[1:])] == pytest.approx([DT] * 11)
    assert clock.slips == 0 and clock.slipped_s == 0.0


def test_a_stalled_twin_slips_its_clock_instead_of_bursting(monkeypatch):
    returned, clock = _run(monkeypatch, True, stall_before=5, stall_s=0.2)
    gaps = [b - a for a, b in zip(returned, returned[1:])]
    assert gaps[4] == pytest.approx(0.2)  # the stall itself (the car had the frame all that time)
    assert gaps[5:] == pytest.approx([DT] * 6)  # then a period a frame again: every frame can be answered
    assert clock.slips == 1 and clock.slipped_s == pytest.approx(0.2 - DT)
    assert clock.max_late_s == pytest.approx(0.2 - DT)
    assert clock.log == [(pytest.approx(5 * DT, abs=1e-3), pytest.approx((0.2 - DT) * 1e3, abs=0.1))]


def test_without_slipping_the_twin_catches_up_in_a_burst(monkeypatch):
    returned, clock = _run(monkeypatch, False, stall_before=5, stall_s=0.2)
    gaps = [b - a for a, b in zip(returned, returned[1:])]
    assert gaps[5:9] == pytest.approx([0.0] * 4)  # four periods stepped at once: answers for them cannot come
    assert returned[-1] == pytest.approx(100.0 + 12 * DT)  # back on the wall clock's schedule
    assert clock.slips == 5
