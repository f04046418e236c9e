"""``snowlane bench train``: gradient updates per second and policy forward latency, per algorithm."""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

import snowlane  # noqa: F401  (registers the env)
from snowlane.agents.common import ReplayBuffer
from snowlane.agents.config import ALGORITHMS, preset
from snowlane.agents.networks import conv_flops, count_parameters
from snowlane.agents.registry import make_agent


@dataclass(frozen=True)
class TrainBenchConfig:
    """Arguments of ``snowlane bench train``."""

    seconds: float = 3.0
    """Wall time of the update loop per algorithm (s)."""
    image_size: int = 64
    """Camera image side for ar-cadpg (px)."""
    forward_calls: int = 200
    """Policy calls timed for the forward latency."""
    replay_rows: int = 40_000
    """Rows in the replay the updates sample from (the shipped budget's 40 000 steps): the 1 500 collected
    transitions repeated, as a late training's replay would be sized."""


VARIANTS = {**{a: (a, {}) for a in ALGORITHMS},
            "ar-cadpg-fixed-visual": ("ar-cadpg", {"freeze_visual": True}),
            "ar-cadpg-fixed-visual-uncached": ("ar-cadpg", {"freeze_visual": True, "cached_shifts": 0})}
"""Bench name -> (algorithm, config overrides): the four, and AR-CADPG with its visual layers fixed after
``train --pretrain-road`` (its RL updates; the weights need not be pretrained for the timing), with the replay's
cache of their features (the default) and without it."""


def bench_train(cfg: TrainBenchConfig) -> dict:
    torch.set_num_threads(1)
    result = {}
    for name, (algo, overrides) in VARIANTS.items():
        image = algo == "ar-cadpg"
        env = gym.make("snowlane/LaneKeeping-v0", observation="image" if image else "state",
                       width=cfg.image_size, height=cfg.image_size)
        acfg = preset(algo, **overrides)
        agent = make_agent(acfg, env.observation_space, env.action_space, seed=0)
        collected = ReplayBuffer(2000, agent.spec, agent.action_dim, seed=0)
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=0)
        for k in range(1500):
            a = rng.uniform(-1, 1, 2).astype(np.float32)
            nxt, r, term, trunc, _ = env.step(a)
            collected.add(obs, a, r, nxt, term, trunc)
            obs = nxt if not (term or trunc) else env.reset(seed=k)[0]
        replay = _repeated(collected, max(cfg.replay_rows, collected.size))
        agent.fit_normalizer(replay)
        agent.update(replay)
        cached = replay.visual is not None
        if cached:  # a late training's cache: every row computed once, but the one each step writes
            replay.fill_visual()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < cfg.seconds:
            if cached:  # one new frame per update (updates_per_step 1): in the long run each is computed once
                replay.visual_known[n % replay.size] = False
                replay.fill_visual(np.array([n % replay.size]))
            agent.update(replay)
            n += 1
        ups = n / (time.perf_counter() - t0)
        state = agent.initial_state()
        agent.act(obs, state)
        t0 = time.perf_counter()
        for _ in range(cfg.forward_calls):
            _, state = agent.act(obs, state)
        fwd = (time.perf_counter() - t0) / cfg.forward_calls * 1e3
        policy_params = sum(count_parameters(agent.nets[k]) for k in agent.policy_nets)
        entry = {"updates_per_s": round(ups, 1), "forward_ms": round(fwd, 3), "batch": acfg.batch_size,
                 "replay_rows": replay.size, "policy_parameters": policy_params}
        if acfg.encoder == "recurrent":
            entry["window_steps"] = acfg.burn_in + acfg.sequence_length
        if cached:
            entry["cached_shifts"] = replay.visual.shape[1]
        if image:
            entry["image"] = f"{cfg.image_size}x{cfg.image_size}"
            entry["encoder_flops_per_frame"] = conv_flops(agent.nets["encoder"], agent.spec.image_shape)
        result[name] = entry
        env.close()
    result["threads"] = 1
    return result


def _repeated(replay: ReplayBuffer, rows: int) -> ReplayBuffer:
    """A replay of ``rows`` rows: ``replay``'s (whole episodes) repeated, each copy's episodes numbered anew."""
    out = ReplayBuffer(rows, replay.spec, replay.action.shape[1], seed=0)
    n, copies = replay.size, -(-rows // replay.size)
    for name in ("image", "vector", "action", "reward", "terminated", "is_final"):
        src = getattr(replay, name)
        if src is not None:
            getattr(out, name)[:] = np.concatenate([src[:n]] * copies)[:rows]
    episodes = replay.episode[:n] - replay.episode[0]
    span = int(episodes.max()) + 1
    out.episode[:] = np.concatenate([episodes + c * span for c in range(copies)])[:rows]
    out.is_final[n - 1::n] = True  # each copy's last row: its episode goes on in no copy
    out.size, out.ptr, out.episode_id = rows, 0, int(out.episode.max()) + 1
    return out
