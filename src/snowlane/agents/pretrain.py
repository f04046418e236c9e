"""AR-CADPG's eyes first: the visual layers learn the road before reinforcement learning does.

``snowlane train ar-cadpg --pretrain-road N``: N frames of the training env are collected by a noisy Stanley
driver that steers on the road the twin knows (the truth ``info["road_ahead"]``, never the policy's input), the
CNN, its attention and the visual layer are fitted with the road head (``networks.RoadHead``) to predict what
each frame shows of the road ahead, and are then frozen (``AgentConfig.freeze_visual``) while the critic, the
actor and the fusion layers learn on top of them. The camera's branch so carries the road by construction
(a supervised task the kinematics cannot answer for it) instead of waiting for a critic's gradient to discover
it, which the joint auxiliary loss (``--aux-road``) did not manage in the shipped budget.

The driver's noise is an Ornstein-Uhlenbeck process on the steering, so the frames hold the car off-centre
and askew as a learning policy will be, and Stanley brings it back. Episodes are the run's own training
seeds, numbered from ``PRETRAIN_EPISODE_BASE`` (far above what the RL loop reaches); whole episodes are held
out to score the fit (R² per target, in ``report``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from snowlane.agents.classical import Stanley
from snowlane.agents.common import OUNoise
from snowlane.agents.feedforward import random_shift
from snowlane.agents.networks import CNNAttentionEncoder, RoadHead
from snowlane.contract.observation import IMAGE_KEY, ROAD_AHEAD_KEY, ROAD_AHEAD_NAMES, ROAD_AHEAD_STATIONS_M

PRETRAIN_EPISODE_BASE = 900_000
"""Episode index of the first collection episode inside the run's training-seed block (``seeds.train_seed``)."""


@dataclass
class RoadFrames:
    """Frames (N, H, W, 3) uint8, their road targets (N, len(ROAD_AHEAD_NAMES)) and the episode of each."""

    images: np.ndarray
    targets: np.ndarray
    episodes: np.ndarray


def cubic_from_offsets(offsets: np.ndarray) -> np.ndarray:
    """The centreline cubic c0..c3 through the offsets at ``ROAD_AHEAD_STATIONS_M`` (least squares)."""
    x = np.asarray(ROAD_AHEAD_STATIONS_M, np.float64)
    return np.linalg.lstsq(np.vander(x, 4, increasing=True), np.asarray(offsets, np.float64), rcond=None)[0]


class NoisyStanley:
    """Stanley on the road truth with the agents' OU noise on its steering (theta per step, sigma in steering units)."""

    def __init__(self, seed: int, sigma: float = 0.2, theta: float = 0.15):
        self.stanley = Stanley()
        self.noise = OUNoise(1, sigma, np.random.default_rng(seed), theta=theta)

    def reset(self) -> None:
        self.noise.reset()

    def __call__(self, info: dict) -> np.ndarray:
        road = np.asarray(info[ROAD_AHEAD_KEY], np.float64)
        obs = np.concatenate([[0.0, 0.0, info["speed_mps"]], cubic_from_offsets(road[:len(ROAD_AHEAD_STATIONS_M)])])
        a = np.asarray(self.stanley(obs), np.float32)
        a[0] = np.clip(a[0] + self.noise()[0], -1.0, 1.0)
        return a


def collect_road_frames(env, frames: int, episode_seed, seed: int, max_episode_steps: int = 900) -> RoadFrames:
    """``frames`` observations of ``env`` (made with ``road_ahead=True``) driven by :class:`NoisyStanley`;
    ``episode_seed(k)`` gives the env seed of collection episode k."""
    if frames < 2:
        raise ValueError(f"road pretraining needs at least 2 frames, got {frames}")
    driver = NoisyStanley(seed)
    images, targets, episodes = [], [], []
    k = 0
    while len(images) < frames:
        obs, info = env.reset(seed=episode_seed(k))
        if ROAD_AHEAD_KEY not in info:
            raise ValueError("road pretraining needs an image env made with road_ahead=True")
        driver.reset()
        for _ in range(max_episode_steps):
            images.append(obs[IMAGE_KEY])
            targets.append(info[ROAD_AHEAD_KEY])
            episodes.append(k)
            if len(images) >= frames:
                break
            obs, _, term, trunc, info = env.step(driver(info))
            if term or trunc:
                break
        k += 1
    return RoadFrames(np.stack(images), np.stack(targets).astype(np.float32), np.asarray(episodes))


def r2_scores(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Coefficient of determination per ``ROAD_AHEAD_NAMES`` target."""
    ss_res = ((pred - truth) ** 2).sum(0)
    ss_tot = ((truth - truth.mean(0)) ** 2).sum(0)
    return {n: float(1 - r / max(t, 1e-12)) for n, r, t in zip(ROAD_AHEAD_NAMES, ss_res, ss_tot)}


def pretrain_visual(encoder: CNNAttentionEncoder, head: RoadHead, data: RoadFrames, epochs: int, seed: int,
                    batch_size: int = 64, lr: float = 1e-3, shift_px: int = 4, holdout: float = 0.2) -> dict:
    """Fit the visual layers and the head on ``data`` (Huber loss, each target in units of its standard deviation on
    the training frames, which become the head's ``scale``; DrQ shifts), whole episodes held out; return the
    per-epoch losses, the held-out loss before and after, and the held-out R² per target. The visual layers are
    left frozen."""
    gen = torch.Generator().manual_seed(seed)
    eps = np.unique(data.episodes)
    n_test = max(1, int(round(holdout * len(eps)))) if len(eps) > 1 else 0
    test_eps = np.random.default_rng(seed).choice(eps, n_test, replace=False) if n_test else np.array([], int)
    test = np.isin(data.episodes, test_eps)
    train_idx = np.flatnonzero(~test)
    images = torch.as_tensor(data.images).permute(0, 3, 1, 2)  # NCHW uint8, as the replay hands them
    targets = torch.as_tensor(data.targets)
    # each target in its own spread on these frames (the head's unit; the far offsets swing ten times the near)
    head.scale.copy_(torch.as_tensor(data.targets[train_idx].std(0)).clamp_min(1e-3))
    params = encoder.visual_parameters() + list(head.parameters())
    held_out_before = _loss(encoder, head, images, targets, test) if test.any() else None
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=lr, foreach=True)
    losses = []
    for _ in range(epochs):
        order = torch.as_tensor(train_idx)[torch.randperm(len(train_idx), generator=gen)]
        total = 0.0
        for i in range(0, len(order), batch_size):
            idx = order[i:i + batch_size]
            zv, _ = encoder.visual_features(random_shift(images[idx], shift_px, gen))
            loss = head.loss(zv, targets[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / max(len(order), 1))
    for p in encoder.visual_parameters():
        p.requires_grad_(False)
        p.grad = None
    report = {"frames": len(data.images), "episodes": int(len(eps)), "held_out_episodes": sorted(int(e) for e in test_eps),
              "held_out_frames": int(test.sum()),
              "epochs": epochs, "train_loss": [round(x, 5) for x in losses]}
    if test.any():
        report["held_out_loss"] = [round(held_out_before, 5), round(_loss(encoder, head, images, targets, test), 5)]
        report["held_out_r2"] = {k: round(v, 4) for k, v in
                                 r2_scores(_predict(encoder, head, images, test), data.targets[test]).items()}
    return report


@torch.no_grad()
def _visual(encoder, images: torch.Tensor, rows: np.ndarray) -> torch.Tensor:
    """z_v of the selected frames, 256 at a time."""
    chunks = np.array_split(np.flatnonzero(rows), max(1, int(rows.sum()) // 256))
    return torch.cat([encoder.visual_features(images[torch.as_tensor(c)])[0] for c in chunks])


@torch.no_grad()
def _predict(encoder, head, images: torch.Tensor, rows: np.ndarray) -> np.ndarray:
    return head(_visual(encoder, images, rows)).numpy()


@torch.no_grad()
def _loss(encoder, head, images: torch.Tensor, targets: torch.Tensor, rows: np.ndarray) -> float:
    return float(head.loss(_visual(encoder, images, rows), targets[torch.as_tensor(np.flatnonzero(rows))]))
