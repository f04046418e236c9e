"""Plumbing the agents use, apart from any agent: observation specs, replay buffers, exploration noise,
Polyak updates, checkpoint files.

Replay stores every observation once: row ``t`` holds the observation, the action taken
from it and the reward; the next observation is row ``t + 1``. When an episode ends, its
final observation is written as an extra row with ``is_final = True`` (no action), so
the frames of an 8x10^5-transition image replay are stored once, as uint8.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch

from snowlane.contract.files import load_torch
from snowlane.contract.observation import ActionHistory, action_history_space


# ---------------------------------------------------------------------------- observations
@dataclass(frozen=True)
class ObsSpec:
    """How an env's observation splits into an optional uint8 image and a float vector."""

    image_key: str | None
    """Key of the HxWx3 uint8 image in a Dict observation, or None."""
    image_shape: tuple[int, int, int] | None
    """(H, W, C) of the image."""
    vector_keys: tuple[str, ...]
    """Dict keys flattened into the vector, in order; () for a Box observation."""
    vector_dim: int

    @staticmethod
    def from_space(space: gym.Space) -> ObsSpec:
        if isinstance(space, gym.spaces.Box):
            if space.dtype == np.uint8 and len(space.shape) == 3:
                return ObsSpec(None, tuple(space.shape), (), 0)  # a bare image observation
            return ObsSpec(None, None, (), int(np.prod(space.shape)))
        if isinstance(space, gym.spaces.Dict):
            image_key, image_shape, keys, dim = None, None, [], 0
            for k, sub in space.spaces.items():
                if not isinstance(sub, gym.spaces.Box):
                    raise ValueError(f"observation key {k!r}: only Box sub-spaces are supported, got {sub}")
                if sub.dtype == np.uint8 and len(sub.shape) == 3:
                    if image_key is not None:
                        raise ValueError("observation has more than one image; only one is supported")
                    image_key, image_shape = k, tuple(sub.shape)
                else:
                    keys.append(k)
                    dim += int(np.prod(sub.shape))
            return ObsSpec(image_key, image_shape, tuple(keys), dim)
        raise ValueError(f"unsupported observation space {space}: use a Box or a Dict of Boxes")

    def split(self, obs) -> tuple[np.ndarray | None, np.ndarray]:
        """(image uint8 HxWxC or None, float32 vector) of one observation."""
        if isinstance(obs, dict):
            img = obs[self.image_key] if self.image_key else None
            vec = np.concatenate([np.asarray(obs[k], np.float32).ravel() for k in self.vector_keys]) \
                if self.vector_keys else np.zeros(0, np.float32)
            return img, vec
        if self.image_shape is not None:
            return np.asarray(obs), np.zeros(0, np.float32)
        return None, np.asarray(obs, np.float32).ravel()


class ActionHistoryObservation(gym.Wrapper):
    """The env's observation with :class:`ActionHistory` appended (training a policy that reads its commands;
    outermost, so the history holds what the policy sent, before any delay or perturbation layer)."""

    def __init__(self, env: gym.Env, steps: int):
        super().__init__(env)
        self.history = ActionHistory(steps, env.action_space)
        self.observation_space = action_history_space(env.observation_space, steps, self.history.dim)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.history.reset()
        return self.history.observe(obs), info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.history.push(action)
        return self.history.observe(obs), r, term, trunc, info


class Normalizer:
    """Fixed affine scaling of vector observations, estimated once from warm-up data."""

    def __init__(self, dim: int):
        self.mean = np.zeros(dim, np.float32)
        self.std = np.ones(dim, np.float32)

    def fit(self, data: np.ndarray) -> None:
        if len(data) > 1:
            self.mean = data.mean(axis=0).astype(np.float32)
            self.std = np.maximum(data.std(axis=0), 1e-3).astype(np.float32)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return (x - torch.as_tensor(self.mean, device=x.device)) / torch.as_tensor(self.std, device=x.device)

    def state_dict(self) -> dict:
        return {"mean": torch.as_tensor(self.mean), "std": torch.as_tensor(self.std)}

    def load_state_dict(self, d: dict) -> None:
        self.mean = d["mean"].numpy().astype(np.float32)
        self.std = d["std"].numpy().astype(np.float32)


# ---------------------------------------------------------------------------- replay
class Batch(NamedTuple):
    """A batch of transitions (images uint8 NCHW on the device, or None)."""

    image: torch.Tensor | None
    vector: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_image: torch.Tensor | None
    next_vector: torch.Tensor
    terminated: torch.Tensor
    behaviour: torch.Tensor | None = None
    """(B,) 1 where ``action`` is a recorded command the policy should stay near (TD3+BC's term); None: no term."""
    aux: torch.Tensor | None = None
    """(B, K) auxiliary targets of the observation (NaN rows: none was given), or None (the replay keeps none)."""
    visual: torch.Tensor | None = None
    """(B, F) cached visual features of the image (:meth:`ReplayBuffer.cache_visual`), or None: none cached."""
    next_visual: torch.Tensor | None = None
    """(B, F) the same of the next image."""


class SequenceBatch(NamedTuple):
    """Windows of T steps: observations have T + 1 entries (the last is the next observation)."""

    image: torch.Tensor | None
    """(B, T+1, C, H, W) uint8 or None."""
    vector: torch.Tensor
    """(B, T+1, D)."""
    action: torch.Tensor
    """(B, T, A)."""
    reward: torch.Tensor
    """(B, T)."""
    terminated: torch.Tensor
    """(B, T): 1 where the step ended the episode by termination."""
    mask: torch.Tensor
    """(B, T): 1 for real steps, 0 for padding past the episode's end."""
    behaviour: torch.Tensor | None = None
    """(B,) 1 for windows of recorded commands the policy should stay near (TD3+BC's term); None: no term."""


class ReplayBuffer:
    """Circular replay of observation rows (see module doc)."""

    def __init__(self, capacity: int, spec: ObsSpec, action_dim: int, seed: int = 0, aux_dim: int = 0):
        if capacity < 2:
            raise ValueError(f"replay capacity must be at least 2, got {capacity}")
        self.capacity = capacity
        self.spec = spec
        # np.zeros maps pages lazily: an 8e5-frame buffer only costs what is filled
        self.image = np.zeros((capacity, *spec.image_shape), np.uint8) if spec.image_shape else None
        self.vector = np.zeros((capacity, spec.vector_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, bool)
        self.is_final = np.zeros(capacity, bool)  # rows holding an episode's final observation
        self.episode = np.full(capacity, -1, np.int64)
        self.aux = np.full((capacity, aux_dim), np.nan, np.float32) if aux_dim else None
        """Auxiliary targets of each row's observation (``AgentConfig.aux_road``: the road the frame shows)."""
        self.ptr = 0
        self.size = 0
        self.episode_id = 0
        self.rng = np.random.default_rng(seed)
        self.visual = self.visual_known = self._featurize = None

    def cache_visual(self, featurize, shifts: int, dim: int) -> None:
        """Keep each image's visual features, computed once by ``featurize(uint8 images (N, H, W, C)) -> (N,
        shifts, dim)`` when a batch first draws the row, and reused by every batch after (a row rewritten is
        computed anew). Only for features that never change: fixed visual layers (``AgentConfig.freeze_visual``).
        A batch gets one of each row's ``shifts`` variants at random (augmented copies: DrQ's shifts, drawn once
        per row instead of per draw), for the image and the next image independently."""
        if self.image is None:
            raise ValueError("a replay without images has no visual features to cache")
        if shifts < 1:
            raise ValueError(f"cache_visual needs at least 1 variant per image, got {shifts}")
        # lazily mapped like the images: only rows written cost memory
        self.visual = np.zeros((self.capacity, shifts, dim), np.float32)
        self.visual_known = np.zeros(self.capacity, bool)
        self._featurize = featurize

    def fill_visual(self, rows: np.ndarray | None = None) -> int:
        """Compute the visual features of the ``rows`` (all written rows by default) not cached yet; returns
        how many were computed."""
        rows = np.arange(self.size) if rows is None else np.unique(rows)
        missing = rows[~self.visual_known[rows]]
        for part in np.array_split(missing, -(-len(missing) // 256)) if len(missing) else ():  # bounded memory
            self.visual[part] = self._featurize(self.image[part])
        self.visual_known[missing] = True
        return len(missing)

    @property
    def bytes_per_transition(self) -> int:
        per = self.vector.itemsize * self.vector.shape[1] + self.action.itemsize * self.action.shape[1] + 4 + 1 + 1 + 8
        if self.image is not None:
            per += int(np.prod(self.image.shape[1:]))
        if self.aux is not None:
            per += self.aux.itemsize * self.aux.shape[1]
        if self.visual is not None:
            per += self.visual.itemsize * int(np.prod(self.visual.shape[1:]))
        return per

    def _write(self, image, vector, action, reward, terminated, final: bool, aux=None) -> None:
        i = self.ptr
        if self.aux is not None:
            self.aux[i] = np.nan if aux is None else aux
        if self.image is not None:
            self.image[i] = image
        if self.visual_known is not None:
            self.visual_known[i] = False
        self.vector[i] = vector
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = terminated
        self.is_final[i] = final
        self.episode[i] = self.episode_id
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add(self, obs, action, reward: float, next_obs, terminated: bool, truncated: bool,
            aux=None, next_aux=None) -> None:
        """Add one step; ``next_obs`` is stored only when the episode ends here. ``aux`` and ``next_aux``: the
        observations' auxiliary targets (kept when the replay has ``aux_dim``; None: unknown)."""
        img, vec = self.spec.split(obs)
        self._write(img, vec, action, reward, terminated, False, aux)
        if terminated or truncated:
            nimg, nvec = self.spec.split(next_obs)
            self._write(nimg, nvec, np.zeros_like(action), 0.0, False, True, next_aux)
            self.episode_id += 1

    def _invalid_rows(self) -> np.ndarray:
        """Sorted rows that start no transition: episodes' final observations, and the newest row (its
        successor is not written yet, or is the oldest row after a wrap). Every other row is followed by a row
        of its own episode, as :meth:`add` writes them (an episode ends in a final row, the next starts after)."""
        inv = np.flatnonzero(self.is_final[: self.size])
        newest = (self.ptr - 1) % self.capacity
        if newest < self.size and not self.is_final[newest]:
            inv = np.insert(inv, np.searchsorted(inv, newest), newest)
        return inv

    @property
    def transitions(self) -> int:
        """How many rows start a transition (``len(valid_indices())``, without building them)."""
        return self.size - len(self._invalid_rows())

    def valid_indices(self) -> np.ndarray:
        """Rows whose successor row (the next observation) is written and from the same episode."""
        return np.delete(np.arange(self.size), self._invalid_rows())

    def _draw(self, batch_size: int) -> np.ndarray:
        """``batch_size`` rows drawn uniformly from :meth:`valid_indices` without building it: the k-th valid row
        is ``k`` plus the number of invalid rows at or before it, a binary search over the few invalid ones (a
        batch costs the same with 4 000 rows or 800 000)."""
        inv = self._invalid_rows()
        n = self.size - len(inv)
        if n <= 0:
            raise ValueError("replay has no complete transition yet")
        k = self.rng.integers(n, size=batch_size)
        return k + np.searchsorted(inv - np.arange(len(inv)), k, side="right")

    def sample(self, batch_size: int, device: torch.device) -> Batch:
        i = self._draw(batch_size)
        j = (i + 1) % self.capacity
        t = lambda a, dt=torch.float32: torch.as_tensor(a, dtype=dt, device=device)  # noqa: E731
        img = nimg = vis = nvis = None
        if self.image is not None:
            img = t(self.image[i], torch.uint8).permute(0, 3, 1, 2)
            nimg = t(self.image[j], torch.uint8).permute(0, 3, 1, 2)
        if self.visual is not None:
            self.fill_visual(np.concatenate([i, j]))
            k = self.visual.shape[1]
            vis, nvis = t(self.visual[i, self.rng.integers(k, size=len(i))]), t(self.visual[j, self.rng.integers(k, size=len(j))])
        return Batch(img, t(self.vector[i]), t(self.action[i]), t(self.reward[i]), nimg, t(self.vector[j]),
                     t(self.terminated[i]), aux=t(self.aux[i]) if self.aux is not None else None,
                     visual=vis, next_visual=nvis)

    def sample_sequences(self, batch_size: int, length: int, device: torch.device) -> SequenceBatch:
        """Windows of ``length`` steps from one episode each; steps past its end are masked."""
        start = self._draw(batch_size)
        offs = np.arange(length + 1)
        rows = (start[:, None] + offs[None, :]) % self.capacity  # (B, T+1)
        same_ep = self.episode[rows] == self.episode[start][:, None]
        real = ~self.is_final[rows[:, :-1]] & same_ep[:, :-1] & same_ep[:, 1:]
        real = np.cumprod(real, axis=1).astype(bool)  # a step is real only if all before it are
        # observation k is needed while step k-1 is real; clamp padded rows to the last needed one
        need = np.concatenate([np.ones((batch_size, 1), bool), real], axis=1)
        last = need.sum(axis=1) - 1
        rows = np.where(need, rows, rows[np.arange(batch_size), last][:, None])
        steps = rows[:, :-1]
        t = lambda a, dt=torch.float32: torch.as_tensor(a, dtype=dt, device=device)  # noqa: E731
        img = t(self.image[rows], torch.uint8).permute(0, 1, 4, 2, 3) if self.image is not None else None
        return SequenceBatch(img, t(self.vector[rows]), t(self.action[steps]), t(self.reward[steps] * real),
                             t(self.terminated[steps] & real), t(real))


class MixedReplay:
    """Two replays sampled in fixed shares (RLPD's symmetric sampling, Ball et al. 2023): ``share`` of every
    batch from ``offline`` (recorded transitions; their rows are marked as behaviour, see
    :class:`Batch`), the rest from ``online`` (fresh rollouts, where :meth:`add` writes). Without an
    online replay every row comes from the recordings (offline fine-tuning)."""

    def __init__(self, offline: ReplayBuffer, online: ReplayBuffer | None = None, share: float = 0.5):
        if not 0.0 < share <= 1.0:
            raise ValueError(f"the recorded share of a batch must be in (0, 1], got {share}")
        self.offline, self.online, self.share = offline, online, share if online is not None else 1.0

    def add(self, *args, **kwargs) -> None:
        if self.online is None:
            raise ValueError("offline fine-tuning has no online replay to add rollouts to")
        self.online.add(*args, **kwargs)

    def _split(self, batch_size: int) -> tuple[int, int]:
        if self.online is None or self.online.size < 2 or self.online.transitions == 0:
            return batch_size, 0
        k = max(1, int(round(self.share * batch_size)))
        return k, batch_size - k

    def sample(self, batch_size: int, device: torch.device) -> Batch:
        return self._mixed(Batch, batch_size, lambda r, n: r.sample(n, device), device)

    def sample_sequences(self, batch_size: int, length: int, device: torch.device) -> SequenceBatch:
        return self._mixed(SequenceBatch, batch_size, lambda r, n: r.sample_sequences(n, length, device), device)

    def _mixed(self, kind, batch_size: int, draw, device):
        """``draw(replay, n)`` from each replay in its share, concatenated, the recorded rows marked."""
        k, rest = self._split(batch_size)
        parts = [(draw(self.offline, k), 1.0)] + ([(draw(self.online, rest), 0.0)] if rest else [])
        fields = {f: None if any(getattr(b, f) is None for b, _ in parts) else torch.cat([getattr(b, f) for b, _ in parts])
                  for f in kind._fields if f != "behaviour"}  # a part without a field (recordings: no aux) drops it
        return kind(**fields, behaviour=torch.cat([torch.full((len(b.reward),), v, device=device) for b, v in parts]))


# ---------------------------------------------------------------------------- noise
class GaussianNoise:
    def __init__(self, dim: int, sigma: float, rng: np.random.Generator):
        self.dim, self.sigma, self.rng = dim, sigma, rng

    def reset(self) -> None:
        pass

    def __call__(self) -> np.ndarray:
        return self.rng.normal(0.0, self.sigma, self.dim).astype(np.float32)


class OUNoise:
    """Ornstein-Uhlenbeck: x += theta (mu - x) dt + sigma sqrt(dt) N(0, 1) (Tessler: sigma 0.2, theta 0.15)."""

    def __init__(self, dim: int, sigma: float, rng: np.random.Generator, theta: float = 0.15, dt: float = 1.0):
        self.dim, self.sigma, self.theta, self.dt, self.rng = dim, sigma, theta, dt, rng
        self.x = np.zeros(dim)

    def reset(self) -> None:
        self.x = np.zeros(self.dim)

    def __call__(self) -> np.ndarray:
        self.x = self.x - self.theta * self.x * self.dt + self.sigma * math.sqrt(self.dt) * self.rng.normal(size=self.dim)
        return self.x.astype(np.float32)


def make_noise(kind: str, dim: int, sigma: float, rng: np.random.Generator):
    if kind == "gaussian":
        return GaussianNoise(dim, sigma, rng)
    if kind == "ou":
        return OUNoise(dim, sigma, rng)
    raise ValueError(f"unknown exploration noise {kind!r}: use 'gaussian' or 'ou'")


# ---------------------------------------------------------------------------- targets, checkpoints
@torch.no_grad()
def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """Polyak: theta' <- tau theta + (1 - tau) theta' (a fixed parameter of ``source``, one that requires no gradient,
    keeps its target as it is)."""
    pairs = [(t, s) for t, s in zip(target.parameters(), source.parameters()) if s.requires_grad]
    tps, sps = [t for t, _ in pairs], [s for _, s in pairs]
    if not tps:  # a parameter-free network (the vector encoder)
        return
    torch._foreach_mul_(tps, 1.0 - tau)  # one call for every tensor, the numbers of a per-tensor loop
    torch._foreach_add_(tps, sps, alpha=tau)


def file_hash(path) -> str:
    """sha256 prefix (16 hex digits) of a file, '' when there is none (recorded beside results)."""
    if not path or not Path(path).exists():
        return ""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def save_checkpoint(path, tensors: dict) -> None:
    """A nested dict of tensors and plain numbers, loadable with ``weights_only=True``."""
    torch.save(tensors, path)


def load_checkpoint(path, device: str | torch.device = "cpu") -> dict:
    """Load without executing code (``torch.load(weights_only=True)``); clear error on bad files."""
    return load_torch(path, "checkpoint", device)
