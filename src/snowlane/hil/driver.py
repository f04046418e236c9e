"""An emulated person at the gamepad, for ``snowlane record --manual`` against an emulated reality.

On the real car a person drives when no policy can yet (:mod:`snowlane.real.gamepad`). In a twin
session that person is emulated: they see the track as it is (the twin's true pose against the
lane), react with a delay, steer a little unevenly and drive slowly, and their sticks feed the
car stack's :class:`~snowlane.real.gamepad.GamepadPolicy`, so the car records exactly what it
would with a real pad. The truth stays on the twin's side: the recording holds only the sticks'
commands, as the car sent them.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from snowlane.agents.classical import SpeedPolicy, Stanley
from snowlane.contract.observation import state_vector


@dataclass(frozen=True)
class DriverConfig:
    reaction_s: float = 0.1
    """The person's delay between what happens and their hands (s)."""
    unevenness: float = 0.03
    """Their steering wanders by this much (1 sigma, JetRacer units; a slow random walk)."""
    cruise_mps: float = 0.8
    """The speed they hold on straights (m/s)."""
    seed: int = 0


class EmulatedDriver:
    """``driver() -> (steering, throttle)``: the sticks now, from the twin env's truth."""

    def __init__(self, env, cfg: DriverConfig = DriverConfig()):
        self.env, self.cfg = env, cfg
        self.controller = Stanley(speed=SpeedPolicy(cruise_mps=cfg.cruise_mps, lateral_accel_mps2=0.8))
        self.rng = np.random.default_rng(cfg.seed)
        dt = env.config.physics.control_dt_s
        self.delay = deque(maxlen=max(int(round(cfg.reaction_s / dt)), 0) + 1)
        self.wander, self.decay = 0.0, math.exp(-dt / 0.5)

    def __call__(self) -> tuple[float, float]:
        e = self.env
        seen = state_vector(e.proj.lateral_m, e.proj.heading_rad, e.state.vx, e.coefficients())
        self.delay.append(np.asarray(self.controller(seen), float))
        steering, throttle = self.delay[0]
        c = self.cfg
        self.wander = self.decay * self.wander + math.sqrt(1 - self.decay ** 2) * c.unevenness * self.rng.normal()
        return float(np.clip(steering + self.wander, -1, 1)), float(np.clip(throttle, -1, 1))
