"""Small composable perturbation layers (STYLE: the reality gap lives in layers, not in branches)."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np


class ActionDeadTime(gym.ActionWrapper):
    """Commands reach the car ``dead_time_s`` later (rounded to whole control periods)."""

    def __init__(self, env: gym.Env, dead_time_s: float, control_dt_s: float | None = None):
        super().__init__(env)
        if dead_time_s < 0:
            raise ValueError(f"dead_time_s must be >= 0, got {dead_time_s}")
        dt = control_dt_s or env.unwrapped.config.physics.control_dt_s
        self.delay = int(round(dead_time_s / dt))
        self.queue: deque = deque()

    def reset(self, **kwargs):
        self.queue = deque([np.zeros(self.action_space.shape, np.float32)] * self.delay)
        return self.env.reset(**kwargs)

    def action(self, action):
        if self.delay == 0:
            return action
        self.queue.append(np.asarray(action, np.float32))
        return self.queue.popleft()


class RandomActionPerturbation(gym.ActionWrapper):
    """Executed action = (1 - alpha) * action + alpha * uniform random action (Tessler's robustness test)."""

    def __init__(self, env: gym.Env, alpha: float, seed: int = 0):
        super().__init__(env)
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
        self.alpha = alpha
        self.rng = np.random.default_rng(seed)

    def action(self, action):
        noise = self.rng.uniform(self.action_space.low, self.action_space.high)
        return ((1.0 - self.alpha) * np.asarray(action, np.float64) + self.alpha * noise).astype(np.float32)
