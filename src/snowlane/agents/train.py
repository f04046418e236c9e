"""``snowlane train ALGO``: the off-policy training loop, periodic held-out evaluation, checkpoints.

Seeds: training episode ``k`` of run seed ``s`` uses env seed ``s * 1_000_000 + k``; the
periodic evaluation uses ``VALIDATION_SEED_BASE + k`` and the Table II protocol
``snowlane.seeds.EVALUATION_SEED_BASE + k`` — three disjoint ranges.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import snowlane  # noqa: F401  (registers the envs)
from snowlane.agents.base import config_from_checkpoint
from snowlane.agents.common import ReplayBuffer, load_checkpoint, save_checkpoint
from snowlane.agents.config import ALGORITHMS, preset
from snowlane.agents.curves import plot_training
from snowlane.agents.registry import make_agent, space_to_json
from snowlane.seeds import VALIDATION_SEED_BASE, train_seed

SNOWLANE_ENV = "snowlane/LaneKeeping-v0"


@dataclass(frozen=True)
class TrainConfig:
    """Arguments of ``snowlane train``."""

    algo: str = "ddpg"
    """ddpg, ar-ddpg, ar-rdpg or ar-cadpg."""
    env: str = SNOWLANE_ENV
    """Any registered Gymnasium env id with a Box action space."""
    town: str = "all"
    """Training towns (snowlane env only): a name, a comma list, or 'all'."""
    friction: float = 0.6
    """Tyre-road friction in training (paper: 0.6)."""
    snow: str = "heavy"
    """Snow level in training."""
    image_size: int = 64
    """Camera image side (px) for ar-cadpg."""
    steps: int = 100_000
    """Environment steps."""
    learning_starts: int = 2_000
    """Random-action steps before learning (they also fix the observation normaliser)."""
    updates_per_step: float = 1.0
    """Gradient updates per environment step."""
    replay_size: int = 800_000
    """Replay capacity (paper: 8e5)."""
    eval_every: int = 10_000
    """Evaluate (no adversary, no noise) every this many steps."""
    eval_episodes: int = 5
    """Held-out episodes per evaluation."""
    eval_max_steps: int = 900
    """Step cap of an evaluation episode."""
    seed: int = 0
    """Run seed (network init, exploration, training episodes)."""
    out: str = ""
    """Output folder (default runs/train/<algo>)."""
    resume: str = ""
    """Checkpoint to resume from (weights, optimisers, step count)."""
    device: str = "cpu"
    """'cpu' or 'cuda'."""
    batch_size: int = 0
    """Override the algorithm's batch size (0 keeps it)."""
    actor_lr: float = 0.0
    """Override the actor/adversary learning rate (0 keeps the paper's 2e-5)."""
    critic_lr: float = 0.0
    """Override the critic learning rate (0 keeps the paper's 2e-4)."""
    progress: bool = True
    """Show a progress bar."""

    def validate(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}: choose one of {', '.join(ALGORITHMS)}")
        if self.steps <= 0 or self.learning_starts < 0 or self.eval_every <= 0 or self.eval_episodes <= 0:
            raise ValueError("steps and eval_every must be positive, learning_starts >= 0")
        if self.replay_size < 1000:
            raise ValueError(f"replay_size must be at least 1000, got {self.replay_size}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("--device cuda was asked for but no CUDA device is available")

    def out_dir(self) -> Path:
        return Path(self.out or f"runs/train/{self.algo}")


def make_env(cfg: TrainConfig):
    """The training env; snowlane options only apply to the snowlane env."""
    if cfg.env == SNOWLANE_ENV:
        return gym.make(cfg.env, observation=preset(cfg.algo).observation_mode(), town=cfg.town, friction=cfg.friction, snow=cfg.snow,
                        width=cfg.image_size, height=cfg.image_size)
    try:
        return gym.make(cfg.env)
    except gym.error.Error as e:
        raise ValueError(f"cannot make env {cfg.env!r}: {e}") from None


def agent_config(cfg: TrainConfig):
    over = {}
    if cfg.batch_size:
        over["batch_size"] = cfg.batch_size
    if cfg.actor_lr:
        over["actor_lr"] = cfg.actor_lr
    if cfg.critic_lr:
        over["critic_lr"] = cfg.critic_lr
    return preset(cfg.algo, **over)


def evaluate(agent, env, episodes: int, seed_base: int, max_steps: int) -> dict:
    """Deterministic actor, no adversary; returns mean return and (snowlane) lateral RMSE."""
    returns, rmses, departures = [], [], 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed_base + k)
        state = agent.initial_state()
        ret, errs = 0.0, []
        for _ in range(max_steps):
            a, state = agent.act(obs, state, explore=False)
            obs, r, term, trunc, info = env.step(agent.to_env(a))
            ret += float(r)
            if "lateral_error_m" in info:
                errs.append(info["lateral_error_m"])
            if term or trunc:
                departures += info.get("event") in ("departure", "collision", "stall")
                break
        returns.append(ret)
        if errs:
            rmses.append(math.sqrt(float(np.mean(np.square(errs)))))
    out = {"return": float(np.mean(returns)), "return_std": float(np.std(returns))}
    if rmses:
        out["rmse_m"] = float(np.mean(rmses))
        out["departures"] = departures
    return out


def train(cfg: TrainConfig) -> dict:
    """Train, evaluate periodically, write checkpoints, metrics, config and the training curve."""
    cfg.validate()
    torch.set_num_threads(1)
    out = cfg.out_dir()
    out.mkdir(parents=True, exist_ok=True)
    env, eval_env = make_env(cfg), make_env(cfg)
    acfg = agent_config(cfg)
    start_step = 0
    if cfg.resume:
        ck = load_checkpoint(cfg.resume, cfg.device)
        acfg = config_from_checkpoint(ck)
        if acfg.algo != cfg.algo:
            raise ValueError(f"checkpoint {cfg.resume} is {acfg.algo}, not {cfg.algo}")
    agent = make_agent(acfg, env.observation_space, env.action_space, cfg.seed, cfg.device)
    if cfg.resume:
        agent.load_state_dict(ck)
        start_step = int(ck.get("env_steps", 0))
    replay = ReplayBuffer(cfg.replay_size, agent.spec, agent.action_dim, cfg.seed)
    (out / "config.json").write_text(json.dumps({"train": dataclasses.asdict(cfg), "agent": dataclasses.asdict(acfg),
                                                 "bytes_per_transition": replay.bytes_per_transition}, indent=2))
    metrics_f = open(out / "metrics.csv", "a" if cfg.resume else "w", newline="")
    writer = csv.writer(metrics_f)
    if not cfg.resume:
        writer.writerow(["step", "kind", "return", "rmse_m", "length", "departures", "wall_s"])
    bar = None
    if cfg.progress:

        bar = tqdm(total=cfg.steps, initial=start_step, desc=cfg.algo, unit="step", dynamic_ncols=True)
    rng = np.random.default_rng(cfg.seed)
    episode = start_step // 1000  # a resumed run continues with fresh training seeds
    obs, _ = env.reset(seed=train_seed(cfg.seed, episode))
    state, agent_ready = agent.initial_state(), bool(cfg.resume)
    ep_ret, ep_err, ep_len = 0.0, [], 0
    warm = start_step + cfg.learning_starts if not cfg.resume else start_step + min(cfg.learning_starts, 1000)
    debt, t0, best = 0.0, time.time(), _best_so_far(out) if cfg.resume else -math.inf
    last = {}
    try:
        for step in range(start_step, cfg.steps):
            if step < warm:
                a = rng.uniform(-1, 1, agent.action_dim).astype(np.float32)
            else:
                a, state = agent.act(obs, state, explore=True)
            next_obs, r, term, trunc, info = env.step(agent.to_env(a))
            replay.add(obs, a, float(r), next_obs, term, trunc)
            ep_ret += float(r)
            ep_len += 1
            if "lateral_error_m" in info:
                ep_err.append(info["lateral_error_m"])
            obs = next_obs
            if term or trunc:
                rmse = math.sqrt(float(np.mean(np.square(ep_err)))) if ep_err else float("nan")
                writer.writerow([step + 1, "train", round(ep_ret, 4), round(rmse, 5), ep_len,
                                 int(info.get("event") in ("departure", "collision", "stall")), round(time.time() - t0, 1)])
                last.update(ret=ep_ret, rmse=rmse)
                episode += 1
                obs, _ = env.reset(seed=train_seed(cfg.seed, episode))
                state = agent.initial_state()
                agent.reset_noise()
                ep_ret, ep_err, ep_len = 0.0, [], 0
            if step + 1 == warm and not cfg.resume:
                agent.fit_normalizer(replay)
            if step + 1 >= warm:
                agent_ready = True
                debt += cfg.updates_per_step
                while debt >= 1.0:
                    agent.update(replay)
                    debt -= 1.0
            if (step + 1) % cfg.eval_every == 0 and agent_ready:
                ev = evaluate(agent, eval_env, cfg.eval_episodes, VALIDATION_SEED_BASE, cfg.eval_max_steps)
                writer.writerow([step + 1, "eval", round(ev["return"], 4), round(ev.get("rmse_m", float("nan")), 5),
                                 "", ev.get("departures", ""), round(time.time() - t0, 1)])
                metrics_f.flush()
                _save(agent, out / "checkpoint.pt", step + 1, cfg, env)
                if ev["return"] > best:
                    best = ev["return"]
                    _save(agent, out / "best.pt", step + 1, cfg, env)
                last.update(eval_ret=ev["return"], eval_rmse=ev.get("rmse_m"))
            if bar is not None:
                bar.update(1)
                if (step + 1) % 200 == 0 and last:
                    bar.set_postfix({k: f"{v:.3g}" for k, v in last.items() if v is not None}, refresh=False)
    finally:
        if bar is not None:
            bar.close()
        metrics_f.close()
    _save(agent, out / "checkpoint.pt", cfg.steps, cfg, env)
    if not (out / "best.pt").exists():
        _save(agent, out / "best.pt", cfg.steps, cfg, env)
    export_policy(out / "best.pt", out / "policy.pt")

    plot_training([out], out / "training.png")
    env.close()
    eval_env.close()
    return {"out": str(out), "steps": cfg.steps, "wall_s": round(time.time() - t0, 1),
            "updates": agent.updates, "bytes_per_transition": replay.bytes_per_transition, **last}


def _best_so_far(out: Path) -> float:
    """Best validation return already in metrics.csv (a resumed run keeps best.pt unless it beats it)."""
    try:
        rows = list(csv.DictReader(open(out / "metrics.csv")))
    except FileNotFoundError:
        return -math.inf
    ev = [float(r["return"]) for r in rows if r["kind"] == "eval"]
    return max(ev) if ev else -math.inf


def _save(agent, path: Path, env_steps: int, cfg: TrainConfig, env) -> None:
    d = agent.state_dict(with_training=True)
    d["env_steps"] = env_steps
    d["obs_mode"] = agent.cfg.observation_mode()
    d["image_size"] = cfg.image_size
    d["env"] = cfg.env
    d["observation_space"] = space_to_json(env.observation_space)
    d["action_space"] = space_to_json(env.action_space)
    tmp = path.with_suffix(".tmp")
    save_checkpoint(tmp, d)
    tmp.replace(path)  # never leave a half-written checkpoint


POLICY_KEYS = ("config", "norm", "updates", "action_low", "action_high", "env_steps", "obs_mode", "image_size", "env",
               "observation_space", "action_space")
EXPORTED_NETS = ("encoder", "actor", "critic", "adversary")
"""What a shipped policy keeps: the networks to act, and the critic and adversary that fine-tuning
continues from (targets and optimiser states are rebuilt from them)."""


def export_policy(checkpoint: Path, out: Path) -> Path:
    """A copy of a training checkpoint without targets and optimiser states: small, for shipping."""
    ck = load_checkpoint(checkpoint)
    keep = {k: ck[k] for k in POLICY_KEYS if k in ck}
    keep["nets"] = {k: v for k, v in ck["nets"].items() if k in EXPORTED_NETS}
    save_checkpoint(out, keep)
    return out
