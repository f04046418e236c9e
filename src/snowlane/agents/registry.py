"""One way to turn a name into a controller: shipped policies, classical baselines, checkpoints.

* ``make_policy("ar-rdpg")`` reads the shipped ``snowlane/policies/ar-rdpg.pt``;
  ``make_policy("stanley")`` builds a classical controller; any other name is a checkpoint path
  (``policy.pt``, ``best.pt`` or ``checkpoint.pt`` of ``snowlane train``). Every result maps an
  observation to an action and says which observation it reads (``.observation``, ``.image_size``).
* ``load_agent(path)`` gives the whole agent behind a checkpoint, critic (and adversary) included
  when the file has them, for fine-tuning: :attr:`LoadedAgent.trained` says which networks came
  from the file. The four policies shipped before the critic was exported are policy-only: their
  critic is freshly initialised and must be warmed up on data (policy evaluation with the actor
  frozen) before it can steer an actor update.

Checkpoints load with ``torch.load(weights_only=True)``; a checkpoint carries the spaces it was
trained on, so a policy of any Gymnasium env loads (older files without them are snowlane ones).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import gymnasium as gym
import numpy as np

from snowlane.agents.base import config_from_checkpoint
from snowlane.agents.classical import CONTROLLERS
from snowlane.agents.common import file_hash, load_checkpoint
from snowlane.agents.config import ALGORITHMS, AgentConfig
from snowlane.agents.feedforward import FeedForwardAgent
from snowlane.agents.recurrent import RecurrentAgent
from snowlane.contract import observation as obs_contract
from snowlane.contract.files import state_dict_error
from snowlane.contract.observation import ActionHistory

CLASSICAL = tuple(CONTROLLERS)
"""Classical controllers by name (they read the state vector)."""
POLICY_NAMES = ALGORITHMS + CLASSICAL
"""Every name ``make_policy`` knows without a path."""


def shipped_policy_path(name: str) -> Path:
    return Path(str(resources.files("snowlane") / "policies" / f"{name}.pt"))


def shipped_names() -> tuple[str, ...]:
    """Every shipped policy: the four algorithms and their variants (e.g. 'ar-rdpg-dr', domain-randomised)."""
    return tuple(sorted(p.stem for p in shipped_policy_path("x").parent.glob("*.pt")))


def checkpoint_path(name: str) -> Path | None:
    """The file behind a policy name (None for classical controllers and 'none')."""
    if name in CLASSICAL or name == "none":
        return None
    is_shipped = name in ALGORITHMS or ("/" not in name and not name.endswith(".pt") and shipped_policy_path(name).exists())
    return shipped_policy_path(name) if is_shipped else Path(name)


def make_agent(cfg: AgentConfig, observation_space: gym.Space, action_space: gym.Space, seed: int = 0,
               device: str = "cpu"):
    """The agent for ``cfg`` on any env with a Box action space and a Box or Dict observation:
    :class:`RecurrentAgent` (AR-RDPG) for the recurrent encoder, :class:`FeedForwardAgent` (DDPG,
    AR-DDPG, and AR-CADPG on the CNN-attention encoder) otherwise."""
    cfg.validate()
    if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(f"agents need a 1-D Box action space, got {action_space}")
    cls = RecurrentAgent if cfg.encoder == "recurrent" else FeedForwardAgent
    return cls(cfg, observation_space, action_space, seed, device)


# ---------------------------------------------------------------------------- spaces in checkpoints
def space_to_json(space: gym.Space) -> str:
    """A Box or Dict-of-Box space as JSON (so a checkpoint stays tensors and plain values)."""
    def enc(s):
        if isinstance(s, gym.spaces.Box):
            return {"box": {"low": s.low.tolist(), "high": s.high.tolist(), "dtype": str(s.dtype)}}
        if isinstance(s, gym.spaces.Dict):
            return {"dict": {k: enc(v) for k, v in s.spaces.items()}}
        raise ValueError(f"cannot store space {s} in a checkpoint: only Box and Dict of Box")
    return json.dumps(enc(space))


def space_from_json(text: str) -> gym.Space:
    def dec(d):
        if "box" in d:
            b = d["box"]
            return gym.spaces.Box(np.array(b["low"], b["dtype"]), np.array(b["high"], b["dtype"]), dtype=b["dtype"])
        return gym.spaces.Dict({k: dec(v) for k, v in d["dict"].items()})
    try:
        return dec(json.loads(text))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"checkpoint has an unreadable observation/action space ({e})") from None


# ---------------------------------------------------------------------------- agents and policies
@dataclass
class LoadedAgent:
    """An agent rebuilt from a checkpoint, with what the checkpoint says about itself."""

    agent: object
    observation: str
    """Observation mode on the snowlane env ('state' or 'image'); 'other' for foreign envs."""
    image_size: int
    env: str
    """The env id it was trained on."""
    trained: tuple[str, ...]
    """Networks whose weights came from the file (the rest are freshly initialised)."""
    path: Path


def load_agent(name_or_path: str | Path, device: str = "cpu") -> LoadedAgent:
    """The full agent behind a shipped name or a checkpoint path (critic kept when the file has it)."""
    name = str(name_or_path)
    if name in CLASSICAL:
        raise ValueError(f"{name!r} is a classical controller, not a learned agent")
    path = checkpoint_path(name)
    if name in ALGORITHMS and not path.exists():
        raise ValueError(f"no shipped policy for {name!r} (expected {path}); train one with 'snowlane train {name}'")
    ck = load_checkpoint(path, device)
    for key in ("config", "nets", "norm"):
        if not isinstance(ck, dict) or key not in ck:
            raise ValueError(f"{path} is not a snowlane policy checkpoint (no {key!r})")
    cfg = config_from_checkpoint(ck)
    size = int(ck.get("image_size", 64))
    if "observation_space" in ck:
        space = space_from_json(ck["observation_space"])
        action_space = space_from_json(ck["action_space"])
    else:  # written before checkpoints carried their spaces: always the snowlane env
        space = obs_contract.observation_space(cfg.observation_mode(), size)
        action_space = gym.spaces.Box(ck["action_low"].numpy(), ck["action_high"].numpy(), dtype=np.float32)
    env = str(ck.get("env", "snowlane/LaneKeeping-v0"))
    mode = str(ck.get("obs_mode") or cfg.observation_mode()) if env.startswith("snowlane/") else "other"
    agent = make_agent(cfg, space, action_space, seed=0, device=device)
    try:
        agent.load_state_dict(ck)
    except RuntimeError as e:  # shapes that do not match the config
        raise ValueError(f"{path}: weights do not fit a {cfg.algo} agent on {space} ({state_dict_error(e)})") from None
    agent.train_mode(False)
    return LoadedAgent(agent, mode, size, env, tuple(sorted(ck["nets"])), Path(path))


class Policy:
    """Observation -> action in the env's units; ``reset()`` at every episode start. A policy trained with an
    action history (``AgentConfig.action_history``) keeps its own last commands and reads them beside the
    observation, so the caller passes the env's observation as for any other policy."""

    def __init__(self, agent, obs_mode: str, image_size: int, name: str):
        self.agent = agent
        self.observation = obs_mode
        self.image_size = image_size
        self.name = name
        self.state = agent.initial_state()
        k = agent.cfg.action_history
        self.history = ActionHistory(k, gym.spaces.Box(agent.low, agent.high, dtype=np.float32)) if k else None

    def reset(self) -> None:
        self.state = self.agent.initial_state()
        if self.history is not None:
            self.history.reset()

    def observe(self, obs):
        """What the agent reads: the observation, with the history where the policy has one."""
        return obs if self.history is None else self.history.observe(obs)

    def __call__(self, obs) -> np.ndarray:
        a, self.state = self.agent.act(self.observe(obs), self.state, explore=False)
        action = self.agent.to_env(a)
        if self.history is not None:
            self.history.push(action)
        return action

    def sent(self, action) -> None:
        """The command that went to the car for the last observation, where it differs from what the policy
        returned (the car stack's speed limit or rate limiter): a policy with an action history reads that."""
        if self.history is not None:
            self.history.replace(action)

    def attention_map(self):
        fn = getattr(self.agent, "attention_map", None)
        return fn() if fn else None


def load_policy(name_or_path: str, device: str = "cpu") -> Policy:
    loaded = load_agent(name_or_path, device)
    name = str(name_or_path)
    shipped = checkpoint_path(name) == shipped_policy_path(name)
    return Policy(loaded.agent, loaded.observation, loaded.image_size, name if shipped else loaded.agent.cfg.algo)


def make_policy(name: str, engine: str = "torch"):
    """A callable controller for any policy name (classical ones read the state vector); None for 'none'.
    ``engine='onnx'`` runs a learned policy's exported graph with ONNX Runtime (:mod:`snowlane.agents.onnx_policy`)."""
    if engine not in ("torch", "onnx"):
        raise ValueError(f"engine must be 'torch' or 'onnx', got {engine!r}")
    if name == "none":
        return None
    if name in CLASSICAL:
        return CONTROLLERS[name]()
    policy = load_policy(name)
    if engine == "onnx":
        from snowlane.agents.onnx_policy import OnnxPolicy

        return OnnxPolicy(policy)
    return policy


def policy_hash(name: str) -> str:
    """sha256 prefix of the checkpoint file behind a policy name ('' for classical controllers)."""
    return file_hash(checkpoint_path(name))
