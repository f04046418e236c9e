"""The agent base class: action scaling, the observation normaliser, the actor/critic/adversary heads with
their targets and optimisers, and the agent's state dict (what a checkpoint holds)."""

from __future__ import annotations

import copy
import dataclasses
import json

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from snowlane.agents.common import Normalizer, ObsSpec, ReplayBuffer, make_noise, soft_update
from snowlane.agents.config import AgentConfig
from snowlane.agents.networks import Actor, Critic


class AgentBase:
    """Subclasses build ``self.nets`` (name -> module) and ``self.optims`` and define act/update."""

    def __init__(self, cfg: AgentConfig, observation_space: gym.Space, action_space: gym.spaces.Box,
                 seed: int, device: str):
        self.cfg = cfg
        self.spec = ObsSpec.from_space(observation_space)
        self.low = np.asarray(action_space.low, np.float32)
        self.high = np.asarray(action_space.high, np.float32)
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise ValueError("agents need a bounded action space")
        self.action_dim = int(action_space.shape[0])
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        """The updates' own draws (augmentation, CAPS's input noise)."""
        self.norm = Normalizer(self.spec.vector_dim)
        self.noise = make_noise(cfg.noise, self.action_dim, cfg.noise_sigma, self.rng)
        self.updates = 0
        self.freeze_policy = False
        """Update only the critic (the encoder, which the actor reads too, stays as it is): a fresh critic is fitted
        to a trained policy before the policy follows it (fine-tuning a policy-only checkpoint)."""
        self.nets: dict[str, nn.Module] = {}
        self.optims: dict[str, torch.optim.Optimizer] = {}
        self.anchor: dict[str, nn.Module] | None = None
        """A frozen copy of the encoder and actor (:meth:`set_anchor`): while set, the actor also stays near what
        that policy does on every sampled state (TD3+BC's term, with its actions where no command was recorded)."""

    def _caps_noise(self, like: torch.Tensor) -> torch.Tensor:
        """N(0, 1) shaped like a batch of normalised observation vectors, zero on the agent's own past commands
        (its action history, the last entries: known exactly), for CAPS's spatial term."""
        noise = torch.randn(like.shape, generator=self.gen).to(like.device)
        noise[..., like.shape[-1] - self.action_dim * self.cfg.action_history:] = 0
        return noise

    def set_anchor(self, source: "AgentBase | None" = None) -> None:
        """Anchor the actor to ``source``'s policy (default: this one as it is now; fine-tuning a trained policy,
        so it does not run away from it where a freshly fitted critic is wrong)."""
        nets = (source or self).nets
        self.anchor = {k: copy.deepcopy(nets[k]).requires_grad_(False).eval() for k in ("encoder", "actor")}

    def _build(self, encoder: nn.Module) -> None:
        """Critic, actor (and adversary) heads on ``encoder``'s features, their targets and optimisers.

        The critic's optimiser also trains the encoder; actor and adversary read features detached.
        """
        cfg, feat, act = self.cfg, encoder.out_dim, self.action_dim
        self.nets = {"encoder": encoder, "critic": Critic(feat, act, cfg.hidden), "actor": Actor(feat, act, cfg.hidden)}
        if cfg.adversary:
            self.nets["adversary"] = Actor(feat, act, cfg.hidden)
        for k in list(self.nets):
            self.nets[k].to(self.device)
            self.nets[f"target_{k}"] = copy.deepcopy(self.nets[k]).requires_grad_(False)
        n = self.nets
        encoder = list(n["encoder"].parameters())  # a group of its own, so fine-tuning can move it slowly
        self.optims = {
            "critic": torch.optim.Adam(([{"params": encoder, "name": "encoder"}] if encoder else [])
                                       + [{"params": list(n["critic"].parameters()), "name": "critic"}], lr=cfg.critic_lr,
                                      foreach=True),
            "actor": torch.optim.Adam(n["actor"].parameters(), lr=cfg.actor_lr, foreach=True)}
        if cfg.adversary:
            self.optims["adversary"] = torch.optim.Adam(n["adversary"].parameters(), lr=cfg.actor_lr, foreach=True)
        # foreach: one kernel call per step for all of a network's tensors (the numbers of the per-tensor loop)

    def _update_targets(self) -> None:
        for k in ("encoder", "critic", "actor", "adversary"):
            if k in self.nets:
                soft_update(self.nets[f"target_{k}"], self.nets[k], self.cfg.tau)

    # ------------------------------------------------------------------ actions
    def to_env(self, a: np.ndarray) -> np.ndarray:
        """[-1, 1] agent units -> the env's action bounds."""
        return (self.low + (np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * (self.high - self.low)).astype(np.float32)

    def _explore(self, a: np.ndarray) -> np.ndarray:
        return np.clip(a + self.noise(), -1.0, 1.0)

    def _tensors(self, obs) -> tuple[torch.Tensor | None, torch.Tensor]:
        img, vec = self.spec.split(obs)
        timg = torch.as_tensor(np.ascontiguousarray(img), device=self.device).permute(2, 0, 1)[None] \
            if img is not None else None
        tvec = self.norm(torch.as_tensor(vec, device=self.device)[None])
        return timg, tvec

    def fit_normalizer(self, replay: ReplayBuffer) -> None:
        """Freeze the vector scaling from what the warm-up collected."""
        self.norm.fit(replay.vector[: replay.size])

    def reset_noise(self) -> None:
        self.noise.reset()

    # ------------------------------------------------------------------ optimisation
    def _step(self, name: str, loss: torch.Tensor, params=None) -> None:
        """Backpropagate ``loss`` and step optimiser ``name``, the gradient norm of ``params`` (default: every
        parameter that optimiser steps) clipped to ``grad_clip``."""
        opt = self.optims[name]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if params is None:
            params = [p for g in opt.param_groups for p in g["params"]]
        torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip, foreach=True)
        opt.step()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self, with_training: bool = True) -> dict:
        """Tensors and plain values only (loads with ``weights_only=True``)."""
        keep = self.nets if with_training else {k: v for k, v in self.nets.items() if k in self.policy_nets}
        d = {"config": json.dumps(dataclasses.asdict(self.cfg)), "nets": {k: m.state_dict() for k, m in keep.items()},
             "norm": self.norm.state_dict(), "updates": self.updates,
             "action_low": torch.as_tensor(self.low), "action_high": torch.as_tensor(self.high)}
        if with_training:
            d["optims"] = {k: o.state_dict() for k, o in self.optims.items()}
        return d

    def load_state_dict(self, d: dict) -> None:
        for k, sd in d["nets"].items():
            if k not in self.nets:
                raise ValueError(f"checkpoint has a network {k!r} this agent does not")
            self.nets[k].load_state_dict(sd)
        for k in d["nets"]:  # an exported policy has no targets: start them at the loaded weights
            if f"target_{k}" in self.nets and f"target_{k}" not in d["nets"]:
                self.nets[f"target_{k}"].load_state_dict(self.nets[k].state_dict())
        missing = set(self.policy_nets) - set(d["nets"])
        if missing:
            raise ValueError(f"checkpoint lacks the policy network(s) {sorted(missing)}")
        self.norm.load_state_dict(d["norm"])
        self.updates = int(d.get("updates", 0))
        for k, sd in d.get("optims", {}).items():
            opt = self.optims[k]
            if len(sd["param_groups"]) != len(opt.param_groups):  # saved before the encoder had a group of its own
                sd = regroup(sd, opt.param_groups)
            opt.load_state_dict(sd)

    policy_nets: tuple[str, ...] = ("encoder", "actor")
    """Networks needed to act; the rest (critic, adversary, targets) only train."""

    def train_mode(self, on: bool) -> None:
        for m in self.nets.values():
            m.train(on)


def config_from_checkpoint(d: dict) -> AgentConfig:
    raw = json.loads(d["config"])
    raw["hidden"] = tuple(raw["hidden"])
    return AgentConfig(**raw)


def regroup(sd: dict, groups: list[dict]) -> dict:
    """An optimiser state saved as one parameter group, split as ``groups`` (an optimiser's param_groups) are:
    consecutive parameters, the saved group's settings, the groups' names."""
    ids = [i for g in sd["param_groups"] for i in g["params"]]
    sizes = [len(g["params"]) for g in groups]
    if len(sd["param_groups"]) != 1 or sum(sizes) != len(ids):
        raise ValueError(f"the checkpoint's optimiser has {len(sd['param_groups'])} group(s) of {len(ids)} parameters, "
                         f"this agent's {len(sizes)} of {sum(sizes)}")
    bounds = np.cumsum([0, *sizes])
    saved = sd["param_groups"][0]
    out = [{**saved, **({"name": g["name"]} if "name" in g else {}), "params": ids[a:b]}
           for g, a, b in zip(groups, bounds[:-1], bounds[1:])]
    return {"state": sd["state"], "param_groups": out}
