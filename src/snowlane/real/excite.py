"""A safe identification signal on top of the policy's commands (``snowlane record --excite``).

System identification needs the commands to move more than a lane-keeping policy moves them:
dead time and lags show in the response to steps, gains in steady turns at several levels, the
ESC's dead band in low throttles. :class:`Exciter` adds random steps (a random binary sequence
with random hold times, seeded) to the policy's steering and throttle, and now and then a short
coast pulse of low throttle, but only where that is safe: on straight stretches (the perceived
curvature small), outside junctions (where the car takes its inputs from the map), with the car
near the lane centre. Anywhere else it is off and the policy drives alone; the policy's own
correction brings the car back after every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ExciteConfig:
    """The identification signal (JetRacer units: steering and throttle in [-1, 1])."""

    steering: float = 0.15
    """Amplitude of the steering steps."""
    throttle: float = 0.12
    """Amplitude of the throttle steps around the policy's throttle."""
    hold_s: tuple[float, float] = (0.25, 1.0)
    """Each level is held for a time drawn uniformly from this range (s)."""
    coast_probability: float = 0.15
    """Chance that a throttle level is a coast pulse instead (throttle drawn in ``coast_throttle``)."""
    coast_throttle: tuple[float, float] = (0.0, 0.2)
    max_curvature: float = 0.5
    """Excite only where the perceived centreline curvature 2*c2 is below this (1/m): straight stretches."""
    max_offset_m: float = 0.07
    """... and the car is within this of the lane centre (m)."""
    seed: int = 0

    def validate(self) -> None:
        if not 0 <= self.steering <= 0.5 or not 0 <= self.throttle <= 0.5:
            raise ValueError(f"excitation amplitudes must lie in [0, 0.5] (they are added to the policy's commands), "
                             f"got steering {self.steering}, throttle {self.throttle}")
        lo, hi = self.hold_s
        if not 0 < lo <= hi:
            raise ValueError(f"excitation hold_s must be (low, high) with 0 < low <= high, got {self.hold_s}")
        if not 0 <= self.coast_probability <= 1 or not 0 <= self.coast_throttle[0] <= self.coast_throttle[1] <= 1:
            raise ValueError("excitation coast_probability must lie in [0, 1] and coast_throttle be 0 <= low <= high <= 1")
        if self.max_curvature <= 0 or self.max_offset_m <= 0:
            raise ValueError("excitation max_curvature and max_offset_m must be positive")


class Exciter:
    """``exciter(steering, throttle, inputs, at_junction, t) -> (steering, throttle)``; ``active`` tells whether
    the last call added anything."""

    def __init__(self, cfg: ExciteConfig):
        cfg.validate()
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.active = False
        self.steps = 0
        """Calls on which the signal was on."""
        self._steer = self._throttle = None  # (level, until) of each channel; None: a coast pulse is a level too

    def reset(self) -> None:
        """A new episode: both channels draw a new level at their next active call."""
        self._steer = self._throttle = None
        self.active = False

    def _level(self, state, t: float, draw) -> tuple[float, float, bool]:
        if state is None or t >= state[1]:
            value, coast = draw()
            state = (value, t + float(self.rng.uniform(*self.cfg.hold_s)), coast)
        return state

    def _steer_level(self):
        return float(self.rng.choice((-1.0, 1.0))) * self.cfg.steering, False

    def _throttle_level(self):
        c = self.cfg
        if self.rng.random() < c.coast_probability:
            return float(self.rng.uniform(*c.coast_throttle)), True
        return float(self.rng.choice((-1.0, 1.0))) * c.throttle, False

    def __call__(self, steering: float, throttle: float, inputs: np.ndarray, at_junction: bool,
                 t: float) -> tuple[float, float]:
        c = self.cfg
        d, curvature = float(inputs[0]), 2.0 * float(inputs[5])
        self.active = not at_junction and abs(curvature) < c.max_curvature and abs(d) < c.max_offset_m
        if not self.active:
            self._steer = self._throttle = None  # steps start afresh on the next straight
            return steering, throttle
        self.steps += 1
        self._steer = self._level(self._steer, t, self._steer_level)
        self._throttle = self._level(self._throttle, t, self._throttle_level)
        steer = float(np.clip(steering + self._steer[0], -1.0, 1.0))
        value, coast = self._throttle[0], self._throttle[2]
        thr = value if coast else throttle + value
        return steer, float(np.clip(thr, -1.0, 1.0))
