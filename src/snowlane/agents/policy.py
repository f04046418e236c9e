"""Trained policies as plain callables: shipped names or checkpoint paths.

``load_policy("ar-rdpg")`` reads ``snowlane/policies/ar-rdpg.pt`` (a policy-only checkpoint
written by ``snowlane train``, loaded with ``weights_only=True``); a path loads any
``policy.pt``, ``best.pt`` or ``checkpoint.pt``. The returned :class:`Policy` maps an env
observation to an env action, keeps the recurrent state itself and is reset per episode.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import gymnasium as gym
import numpy as np

from snowlane.agents.base import config_from_checkpoint
from snowlane.agents.common import load_checkpoint
from snowlane.agents.config import ALGORITHMS, make_agent


def shipped_policy_path(name: str) -> Path:
    return Path(str(resources.files("snowlane") / "policies" / f"{name}.pt"))


def observation_space(obs_mode: str, image_size: int) -> gym.Space:
    """The shape of the LaneKeeping observation a policy was trained on (agents only need shapes,
    so this does not build the env: ``agents/`` stays free of PyBullet)."""
    if obs_mode == "state":
        return gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)  # [d, phi, v, c0, c1, c2, c3]
    if obs_mode == "image":
        return gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
                                "kinematics": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)})  # [v, d, phi]
    raise ValueError(f"unknown observation mode {obs_mode!r} in checkpoint")


class Policy:
    """Observation -> action in the env's units; ``reset()`` at every episode start."""

    def __init__(self, agent, obs_mode: str, image_size: int, name: str):
        self.agent = agent
        self.observation = obs_mode
        self.image_size = image_size
        self.name = name
        self.state = agent.initial_state()

    def reset(self) -> None:
        self.state = self.agent.initial_state()

    def __call__(self, obs) -> np.ndarray:
        a, self.state = self.agent.act(obs, self.state, explore=False)
        return self.agent.to_env(a)

    def attention_map(self):
        fn = getattr(self.agent, "attention_map", None)
        return fn() if fn else None


def load_policy(name_or_path: str, device: str = "cpu") -> Policy:
    if name_or_path in ALGORITHMS:
        path = shipped_policy_path(name_or_path)
        if not path.exists():
            raise ValueError(f"no shipped policy for {name_or_path!r} (expected {path}); train one with "
                             f"'snowlane train {name_or_path}'")
    else:
        path = Path(name_or_path)
    ck = load_checkpoint(path, device)
    for key in ("config", "nets", "norm"):
        if not isinstance(ck, dict) or key not in ck:
            raise ValueError(f"{path} is not a snowlane policy checkpoint (no {key!r})")
    cfg = config_from_checkpoint(ck)
    obs_mode = str(ck.get("obs_mode") or ("image" if cfg.encoder == "cnn-attention" else "state"))
    size = int(ck.get("image_size", 64))
    space = observation_space(obs_mode, size)
    low, high = ck["action_low"].numpy(), ck["action_high"].numpy()
    agent = make_agent(cfg, space, gym.spaces.Box(low, high, dtype=np.float32), seed=0, device=device)
    agent.load_state_dict(ck)
    agent.train_mode(False)
    return Policy(agent, obs_mode, size, cfg.algo)
