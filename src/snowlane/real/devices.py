"""The car's devices behind one small interface: camera, odometry, actuators.

Two families implement it: emulated devices fed by the twin over Zenoh (:mod:`snowlane.hil.car`)
and hardware devices for a real JetRacer (:mod:`snowlane.real.hardware`). The stack only ever
sees these types, so it cannot reach the twin's ground truth.
"""

from __future__ import annotations

from typing import Protocol

from snowlane.contract.devices import Command, Frame, T265Pose  # noqa: F401  (the interface's types)


class Camera(Protocol):
    """A polled camera (the hardware's :class:`~snowlane.real.hardware.CSICameraDevice`). The HIL car's
    :class:`~snowlane.hil.car.ZenohCamera` pushes frames instead: its frame thread blocks in ``recv`` and
    gets each newest frame as it comes, so it has no ``latest``. Either way the stack skips a frame
    whose ``seq`` it has already handled."""

    def latest(self) -> Frame | None:
        """The newest frame (never an older buffered one), or None if none has arrived."""


class Odometry(Protocol):
    def drain(self) -> list[T265Pose]:
        """Every pose sample that arrived since the last call, oldest first."""


class Actuators(Protocol):
    def write(self, cmd: Command) -> None:
        """Send steering and throttle (JetRacer units, calibration applied by the device)."""
