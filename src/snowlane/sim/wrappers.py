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


IMAGE_ABLATIONS = ("camera", "black", "shuffled")


class ImageAblation(gym.ObservationWrapper):
    """What an image policy sees, taken away: ``black`` (every pixel 0), ``shuffled`` (the frame's pixels in a
    fixed random order: its colours stay, where they are goes), and/or ``hide_kinematics`` (d and phi, the
    kinematics after the speed, set to 0). The test of whether a policy uses its camera: it should drive worse
    without the image, and still drive on the image alone."""

    def __init__(self, env: gym.Env, image: str = "camera", hide_kinematics: bool = False, seed: int = 0):
        super().__init__(env)
        if image not in IMAGE_ABLATIONS:
            raise ValueError(f"image must be one of {IMAGE_ABLATIONS}, got {image!r}")
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or "image" not in space.spaces:
            raise ValueError("image ablations apply to the image observation (an image policy)")
        self.image, self.hide_kinematics = image, hide_kinematics
        h, w = space["image"].shape[:2]
        self.order = np.random.default_rng(seed).permutation(h * w)

    def observation(self, obs):
        obs = dict(obs)
        if self.image == "black":
            obs["image"] = np.zeros_like(obs["image"])
        elif self.image == "shuffled":
            img = obs["image"]
            obs["image"] = img.reshape(-1, img.shape[2])[self.order].reshape(img.shape)
        if self.hide_kinematics:
            k = np.array(obs["kinematics"], np.float32)
            k[1:3] = 0.0  # d and phi; an action history after them stays
            obs["kinematics"] = k
        return obs

