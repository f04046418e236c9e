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
import torch
from tqdm import tqdm

import snowlane  # noqa: F401  (registers the envs)
from snowlane.agents.base import config_from_checkpoint
from snowlane.agents.common import ActionHistoryObservation, ReplayBuffer, load_checkpoint, save_checkpoint
from snowlane.agents.config import ALGORITHMS, preset
from snowlane.agents.curves import plot_training
from snowlane.agents.loop import EpisodeEnd, Hook, OffPolicyLoop, evaluate
from snowlane.agents.pretrain import PRETRAIN_EPISODE_BASE, collect_road_frames, pretrain_visual
from snowlane.agents.registry import make_agent, space_to_json
from snowlane.contract.observation import ROAD_AHEAD_KEY, ROAD_AHEAD_NAMES
from snowlane.seeds import VALIDATION_SEED_BASE, train_seed

SNOWLANE_ENV = "snowlane/LaneKeeping-v0"
TRAIN_INPUTS = ("truth", "perceived+map")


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
    kinematics_dropout: float = 0.0
    """ar-cadpg: the share of replayed samples whose d and phi are hidden in each update, so the policy must find
    the lane in its image (0: off; AgentConfig.kinematics_dropout)."""
    inputs: str = "truth"
    """What the policy reads in training (snowlane env): 'truth' (the twin's d, phi, c0..c3) or 'perceived+map' (the
    car's: the centreline DCNN on the snowy frame without desnowing, the route map inside junctions; for ar-cadpg its
    d and phi), so it learns on the errors it will drive with."""
    smooth_temporal: float = 0.0
    """CAPS's temporal smoothness weight (AgentConfig.smooth_temporal; 0: off): consecutive observations (AR-RDPG:
    consecutive steps of its replayed windows) asking for alike commands."""
    smooth_spatial: float = 0.0
    """CAPS's spatial smoothness weight, an input error of --smooth-sigma moving the action
    little (AgentConfig.smooth_spatial; 0: off)."""
    smooth_sigma: float = 0.1
    """CAPS's spatial noise, in the normaliser's standard deviations."""
    aux_road: float = 0.0
    """ar-cadpg: weight of the auxiliary loss that predicts the road the frame shows (the centreline's offsets 0-1.5 m
    ahead and the curvature ahead) from the image's features alone (0: off; AgentConfig.aux_road). Snowlane env only."""
    pretrain_road: int = 0
    """ar-cadpg: before RL, fit the CNN, its attention and the visual layer on this many frames of the training env
    (a noisy Stanley driving on the twin's road truth) to predict the road each frame shows, then keep them fixed
    (agents.pretrain; AgentConfig.freeze_visual). 0: off. Snowlane env only."""
    pretrain_epochs: int = 10
    """Epochs of that fit over the collected frames."""
    cached_shifts: int = 4
    """With --pretrain-road: each replayed frame's fixed visual features are computed once, for this many random
    shifts, and reused (AgentConfig.cached_shifts); 0: recomputed from the pixels in every update."""
    action_history: int = 0
    """The policy also reads its last N commands (0: off; AgentConfig.action_history): what a dead time and
    actuator lags still hold back, e.g. 4 with --reality jetracer-stock (80 ms dead time at 30 Hz)."""
    progress: bool = True
    """Show a progress bar."""
    randomize: str = ""
    """Domain randomisation (snowlane env): 'default' or a ranges file; every training episode draws a reality
    profile (car, actuators, camera, track) from the ranges (snowlane.sim.reality.DEFAULT_RANGES)."""
    reality: str = ""
    """Reality profile every training (and validation) episode plays (snowlane env): 'jetracer-stock' (the plain
    twin with a stock JetRacer's servo and ESC: 80 ms dead time, lags, play, mis-trim, as hil session plays it),
    another shipped name or a profile file; with --randomize a ranges file, the profile its draws start from.
    Empty: the plain twin with ideal actuators (the paper's setting)."""

    def validate(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}: choose one of {', '.join(ALGORITHMS)}")
        if self.steps <= 0 or self.learning_starts < 0 or self.eval_every <= 0 or self.eval_episodes <= 0:
            raise ValueError("steps and eval_every must be positive, learning_starts >= 0")
        if self.inputs not in TRAIN_INPUTS:
            raise ValueError(f"inputs must be one of {TRAIN_INPUTS}, got {self.inputs!r}")
        if self.inputs != "truth" and self.env != SNOWLANE_ENV:
            raise ValueError(f"--inputs {self.inputs} applies to the snowlane env, not {self.env!r}")
        if self.aux_road and self.env != SNOWLANE_ENV:
            raise ValueError(f"--aux-road needs the snowlane env's road truth, not {self.env!r}")
        if self.pretrain_road < 0 or self.pretrain_epochs < 1:
            raise ValueError(f"pretrain_road must be >= 0 frames and pretrain_epochs >= 1, got {self.pretrain_road}, "
                             f"{self.pretrain_epochs}")
        if not 0 <= self.cached_shifts <= 64:
            raise ValueError(f"cached_shifts must be in [0, 64] variants per frame, got {self.cached_shifts}")
        if self.pretrain_road and (self.env != SNOWLANE_ENV or self.algo != "ar-cadpg"):
            raise ValueError("--pretrain-road fits ar-cadpg's image encoder on the snowlane env's road truth")
        if self.replay_size < 1000:
            raise ValueError(f"replay_size must be at least 1000, got {self.replay_size}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("--device cuda was asked for but no CUDA device is available")

    def out_dir(self) -> Path:
        return Path(self.out or f"runs/train/{self.algo}")


def make_env(cfg: TrainConfig):
    """The training env (with the policy's own last commands in its observation when ``action_history``)."""
    env = _base_env(cfg)
    return ActionHistoryObservation(env, cfg.action_history) if cfg.action_history else env


def _base_env(cfg: TrainConfig, road_ahead: bool = False):
    """The env itself (with the road truth in its info for the auxiliary head or ``road_ahead``); snowlane options
    only apply to the snowlane env."""
    if cfg.env == SNOWLANE_ENV:
        mode = preset(cfg.algo).observation_mode()
        car = {} if cfg.inputs == "truth" else {"map_in_junctions": True, "desnow": False,
                                                 **({"perceived_kinematics": True} if mode == "image" else {})}
        road = {"road_ahead": True} if cfg.aux_road or road_ahead else {}  # the road head's targets, in the info
        return gym.make(cfg.env, observation="perceived" if car and mode == "state" else mode, town=cfg.town,
                        friction=cfg.friction, snow=cfg.snow, width=cfg.image_size, height=cfg.image_size,
                        randomize=cfg.randomize, reality=cfg.reality, **car, **road)
    if cfg.randomize or cfg.reality:
        raise ValueError(f"--randomize and --reality apply to the snowlane env, not {cfg.env!r}")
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
    if cfg.kinematics_dropout:
        over["kinematics_dropout"] = cfg.kinematics_dropout
    if cfg.action_history:
        over["action_history"] = cfg.action_history
    if cfg.aux_road:
        over["aux_road"] = cfg.aux_road
    if cfg.pretrain_road:
        over.update(freeze_visual=True, cached_shifts=cfg.cached_shifts)
    if cfg.smooth_temporal or cfg.smooth_spatial:
        over.update(smooth_temporal=cfg.smooth_temporal, smooth_spatial=cfg.smooth_spatial,
                    smooth_sigma=cfg.smooth_sigma)
    return preset(cfg.algo, **over)


class MetricsLog(Hook):
    """``metrics.csv``: a 'train' row per episode, an 'eval' row per evaluation."""

    COLUMNS = ["step", "kind", "return", "rmse_m", "length", "departures", "wall_s"]

    def __init__(self, path: Path, append: bool):
        self.f = open(path, "a" if append else "w", newline="")
        self.writer = csv.writer(self.f)
        if not append:
            self.writer.writerow(self.COLUMNS)
        self.t0 = time.time()

    def on_episode(self, loop, end: EpisodeEnd) -> None:
        self.writer.writerow([end.step, "train", round(end.ret, 4), round(end.rmse_m, 5), end.length, int(end.failed),
                              round(time.time() - self.t0, 1)])

    def evaluation(self, step: int, ev: dict) -> None:
        self.writer.writerow([step, "eval", round(ev["return"], 4), round(ev.get("rmse_m", float("nan")), 5), "",
                              ev.get("departures", ""), round(time.time() - self.t0, 1)])
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class Evaluation(Hook):
    """Every ``every`` steps once learning began: evaluate on held-out seeds, log it, save ``checkpoint.pt``
    and, on a new best validation return, ``best.pt``."""

    def __init__(self, every: int, env, episodes: int, max_steps: int, log: MetricsLog, save, best: float,
                 during_warmup: bool = False):
        self.every, self.env, self.episodes, self.max_steps = every, env, episodes, max_steps
        self.log, self.save, self.best, self.during_warmup = log, save, best, during_warmup

    def on_step(self, loop) -> None:
        if loop.step % self.every or not (loop.ready or self.during_warmup):
            return
        ev = evaluate(loop.agent, self.env, self.episodes, VALIDATION_SEED_BASE, self.max_steps)
        self.log.evaluation(loop.step, ev)
        self.save("checkpoint.pt", loop.step)
        if ev["return"] > self.best:
            self.best = ev["return"]
            self.save("best.pt", loop.step)
        loop.last.update(eval_ret=ev["return"], eval_rmse=ev.get("rmse_m"))


class ProgressBar(Hook):
    def __init__(self, total: int, initial: int, desc: str):
        self.bar = tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True)

    def on_step(self, loop) -> None:
        self.bar.update(1)
        if loop.step % 200 == 0 and loop.last:
            self.bar.set_postfix({k: f"{v:.3g}" for k, v in loop.last.items() if v is not None}, refresh=False)

    def on_end(self, loop) -> None:
        self.bar.close()


def build_agent(cfg: TrainConfig, env):
    """A fresh agent, or the one in ``cfg.resume`` with the env steps it had taken."""
    acfg = agent_config(cfg)
    ck = None
    if cfg.resume:
        ck = load_checkpoint(cfg.resume, cfg.device)
        acfg = config_from_checkpoint(ck)
        if acfg.algo != cfg.algo:
            raise ValueError(f"checkpoint {cfg.resume} is {acfg.algo}, not {cfg.algo}")
        if bool(acfg.aux_road) != bool(cfg.aux_road):
            raise ValueError(f"checkpoint {cfg.resume} was trained with aux_road {acfg.aux_road}; resume it with "
                             f"--aux-road {acfg.aux_road}")
        if acfg.freeze_visual != bool(cfg.pretrain_road):
            raise ValueError(f"checkpoint {cfg.resume} was trained {'with' if acfg.freeze_visual else 'without'} a "
                             f"pretrained, fixed image encoder; resume it {'with' if acfg.freeze_visual else 'without'} "
                             "--pretrain-road (its weights are kept, not refitted)")
        if acfg.action_history != cfg.action_history:
            raise ValueError(f"checkpoint {cfg.resume} reads {acfg.action_history} past commands; resume it with "
                             f"--action-history {acfg.action_history}")
    agent = make_agent(acfg, env.observation_space, env.action_space, cfg.seed, cfg.device)
    if ck is None:
        return agent, 0
    agent.load_state_dict(ck)
    return agent, int(ck.get("env_steps", 0))


def train(cfg: TrainConfig) -> dict:
    """Train, evaluate periodically, write checkpoints, metrics, config and the training curve."""
    cfg.validate()
    torch.set_num_threads(1)
    out = cfg.out_dir()
    out.mkdir(parents=True, exist_ok=True)
    env, eval_env = make_env(cfg), make_env(cfg)
    agent, start = build_agent(cfg, env)
    if cfg.pretrain_road and not cfg.resume:
        pretrain_road(agent, cfg, out)
    road = bool(agent.cfg.aux_road)
    replay = ReplayBuffer(cfg.replay_size, agent.spec, agent.action_dim, cfg.seed,
                          aux_dim=len(ROAD_AHEAD_NAMES) if road else 0)
    (out / "config.json").write_text(json.dumps({"train": dataclasses.asdict(cfg), "agent": dataclasses.asdict(agent.cfg),
                                                 "bytes_per_transition": replay.bytes_per_transition}, indent=2))
    save = lambda name, step: _save(agent, out / name, step, cfg, env)  # noqa: E731
    log = MetricsLog(out / "metrics.csv", append=bool(cfg.resume))
    hooks = [log, Evaluation(cfg.eval_every, eval_env, cfg.eval_episodes, cfg.eval_max_steps, log, save,
                             _best_so_far(out) if cfg.resume else -math.inf, during_warmup=bool(cfg.resume))]
    if cfg.progress:
        hooks.append(ProgressBar(cfg.steps, start, cfg.algo))
    warm = min(cfg.learning_starts, 1000) if cfg.resume else cfg.learning_starts  # a resumed run refills replay
    loop = OffPolicyLoop(agent, env, replay, lambda k: train_seed(cfg.seed, k), random_until=start + warm,
                         fit_normalizer=not cfg.resume, updates_per_step=cfg.updates_per_step, hooks=hooks,
                         aux_key=ROAD_AHEAD_KEY if road else "",
                         seed=cfg.seed, episode=start // 1000, step=start)  # a resumed run gets fresh episode seeds
    t0 = time.time()
    try:
        loop.run(cfg.steps)
    finally:
        log.close()
    save("checkpoint.pt", cfg.steps)
    if not (out / "best.pt").exists():
        save("best.pt", cfg.steps)
    export_policy(out / "best.pt", out / "policy.pt")
    plot_training([out], out / "training.png")
    env.close()
    eval_env.close()
    return {"out": str(out), "steps": cfg.steps, "wall_s": round(time.time() - t0, 1),
            "updates": agent.updates, "bytes_per_transition": replay.bytes_per_transition, **loop.last}


def pretrain_road(agent, cfg: TrainConfig, out: Path) -> dict:
    """Collect ``cfg.pretrain_road`` frames, fit the agent's visual layers and road head on them (then fixed), start
    the target encoder at the result and write ``pretrain.json``."""
    env = _base_env(cfg, road_ahead=True)  # the training env's own frames (with --inputs perceived+map, the car's)
    t0 = time.time()
    try:
        data = collect_road_frames(env, cfg.pretrain_road, lambda k: train_seed(cfg.seed, PRETRAIN_EPISODE_BASE + k),
                                   cfg.seed)
    finally:
        env.close()
    t1 = time.time()
    enc = agent.nets["encoder"]
    report = pretrain_visual(enc, agent.nets["road"], data, cfg.pretrain_epochs, cfg.seed,
                             shift_px=agent.cfg.augment_shift_px)
    agent.nets["target_encoder"].load_state_dict(enc.state_dict())
    report.update(collect_s=round(t1 - t0, 1), fit_s=round(time.time() - t1, 1))
    (out / "pretrain.json").write_text(json.dumps(report, indent=2))
    return report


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
EXPORTED_NETS = ("encoder", "actor", "critic", "adversary", "road")
"""What a shipped policy keeps: the networks to act, the critic and adversary that fine-tuning
continues from (targets and optimiser states are rebuilt from them), and an auxiliary road head (``--aux-road``)."""


def export_policy(checkpoint: Path, out: Path) -> Path:
    """A copy of a training checkpoint without targets and optimiser states: small, for shipping."""
    ck = load_checkpoint(checkpoint)
    keep = {k: ck[k] for k in POLICY_KEYS if k in ck}
    keep["nets"] = {k: v for k, v in ck["nets"].items() if k in EXPORTED_NETS}
    save_checkpoint(out, keep)
    return out
