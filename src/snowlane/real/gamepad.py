"""Driving the car by gamepad (``snowlane record --manual``, ``hil car --policy gamepad``).

When a sim-trained policy cannot yet drive the real car, a person drives it to collect the first
data. :class:`Joystick` reads a gamepad through the Linux joystick API (``/dev/input/js0``: 8-byte
events, no extra package; the JetRacer's own notebooks use the same device through the browser)
and :class:`GamepadPolicy` makes its sticks a policy the car stack runs like any other, so the
recording, the perception, the excitation and the watchdog stay the same.
"""

from __future__ import annotations

import os
import struct
import threading
from dataclasses import dataclass

import numpy as np

JS_EVENT = struct.Struct("<IhBB")
"""struct js_event: time (ms), value (-32767..32767), type, axis or button number (linux/joystick.h)."""
JS_BUTTON, JS_AXIS, JS_INIT = 0x01, 0x02, 0x80


class Joystick:
    """The newest axis and button values of a Linux joystick device, read by a background thread."""

    def __init__(self, path: str = "/dev/input/js0"):
        try:
            self.fd = os.open(path, os.O_RDONLY)
        except OSError as e:
            raise ValueError(f"no gamepad at {path} ({e.strerror}); plug one in or give --gamepad-device") from None
        self.path = path
        self.axes: dict[int, float] = {}
        self.buttons: dict[int, int] = {}
        self.events = 0
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._read, name="gamepad", daemon=True)
        self.thread.start()

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self.fd, JS_EVENT.size * 16)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while len(buf) >= JS_EVENT.size:
                self.handle(buf[:JS_EVENT.size])
                buf = buf[JS_EVENT.size:]

    def handle(self, event: bytes) -> None:
        """One raw event (a bad type is ignored)."""
        _, value, kind, number = JS_EVENT.unpack(event)
        with self.lock:
            self.events += 1
            if kind & ~JS_INIT == JS_AXIS:
                self.axes[number] = max(-1.0, min(1.0, value / 32767.0))
            elif kind & ~JS_INIT == JS_BUTTON:
                self.buttons[number] = int(value)

    def state(self) -> tuple[dict[int, float], dict[int, int]]:
        with self.lock:
            return dict(self.axes), dict(self.buttons)

    def close(self) -> None:
        os.close(self.fd)


@dataclass(frozen=True)
class GamepadConfig:
    """Which stick does what (a standard two-stick pad: left stick steers, right stick's vertical drives)."""

    steering_axis: int = 0
    throttle_axis: int = 3
    """Pushed forward gives negative values on Linux pads: the throttle is its negation."""
    max_throttle: float = 0.5
    """Full stick gives this throttle (a person collecting data should not race)."""
    deadman_button: int = -1
    """Hold this button to drive (-1: none); released, the car brakes to a stop."""


class GamepadPolicy:
    """A policy whose actions come from ``source() -> (steering, throttle)`` in [-1, 1] (a person, or an
    emulated driver in a twin session); :meth:`from_joystick` reads a real pad."""

    observation = "state"

    def __init__(self, source):
        self.source = source

    @classmethod
    def from_joystick(cls, joystick: Joystick, cfg: GamepadConfig = GamepadConfig()) -> GamepadPolicy:
        def read() -> tuple[float, float]:
            axes, buttons = joystick.state()
            if cfg.deadman_button >= 0 and not buttons.get(cfg.deadman_button):
                return 0.0, 0.0
            return axes.get(cfg.steering_axis, 0.0), -axes.get(cfg.throttle_axis, 0.0) * cfg.max_throttle
        return cls(read)

    def __call__(self, obs) -> np.ndarray:
        steering, throttle = self.source()
        return np.clip(np.array([steering, throttle], np.float32), -1.0, 1.0)
