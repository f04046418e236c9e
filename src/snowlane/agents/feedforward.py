"""DDPG, AR-DDPG and AR-CADPG: one feed-forward update rule, read top to bottom.

The encoder (identity for vectors, CNN + CBAM spatial attention for images) belongs to the
critic and is trained by the critic's TD loss; the actor and the adversary read its
features detached (the encoder is shared, as in the paper, without letting the policy
losses pull it). Update:

1. y = r + gamma (1 - terminated) Q'(z', mix(mu'(z'), mu_bar'(z')))     (robust.bootstrap_q)
2. critic + encoder: minimise (Q(z, a) - y)^2 (+ aux_road x the road head's error from the visual features)
3. actor: minimise actor_loss(z)          (on the same s as the adversary)
   (a batch of recorded commands adds TD3+BC's behaviour term: ``robust.behaviour_regularised``;
   CAPS's smoothness terms, when asked for: ``_smoothness``)
4. adversary, every ``adversary_every`` updates: minimise Q under its action
5. Polyak-average every target network.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

from snowlane.agents import robust
from snowlane.agents.base import AgentBase
from snowlane.agents.common import ReplayBuffer
from snowlane.agents.config import AgentConfig
from snowlane.agents.networks import CNNAttentionEncoder, RoadHead, VectorEncoder
from snowlane.contract.observation import ROAD_AHEAD_SCALE


def random_shift(img: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """DrQ-style augmentation: replicate-pad by ``pad`` and crop back at a random offset per image (float out).

    The padding is two index selects of the uint8 rows and columns (clamped indices are replicate padding), in
    the replay's channels-last layout, and the float conversion comes after the crop: about 1.4x faster per
    batch than padding in float (``snowlane bench train``), and the same numbers.
    """
    if pad <= 0:
        return img
    return shifted(img, pad, torch.randint(0, 2 * pad + 1, (img.shape[0], 2), generator=gen))


def shifted(img: torch.Tensor, pad: int, off: torch.Tensor) -> torch.Tensor:
    """Images (N, C, H, W) replicate-padded by ``pad`` and cropped back at offsets ``off`` (N, 2: row, column in
    0..2 pad), as float."""
    n, c, h, w = img.shape
    hwc = img.permute(0, 2, 3, 1)
    padded = hwc.index_select(1, torch.arange(-pad, h + pad).clamp_(0, h - 1)) \
                .index_select(2, torch.arange(-pad, w + pad).clamp_(0, w - 1))
    crops = torch.stack([padded[i, y:y + h, x:x + w] for i, (y, x) in enumerate(off.tolist())])
    return crops.permute(0, 3, 1, 2).float().contiguous()  # NCHW: the kernels, hence the numbers, of a plain batch


class FeedForwardAgent(AgentBase):
    def __init__(self, cfg: AgentConfig, observation_space: gym.Space, action_space: gym.spaces.Box,
                 seed: int = 0, device: str = "cpu"):
        super().__init__(cfg, observation_space, action_space, seed, device)
        spec = self.spec
        if cfg.encoder == "cnn-attention":
            if spec.image_shape is None:
                raise ValueError("the cnn-attention encoder needs an image in the observation")
            encoder = CNNAttentionEncoder(spec.image_shape, spec.vector_dim,
                                          channel_attention=cfg.channel_attention)
        elif cfg.encoder == "vector":
            if spec.image_shape is not None:
                raise ValueError("the vector encoder cannot read an image observation; use cnn-attention")
            encoder = VectorEncoder(spec.vector_dim)
        else:
            raise ValueError(f"FeedForwardAgent does not take the {cfg.encoder!r} encoder")
        self._build(encoder)
        if cfg.aux_road or cfg.freeze_visual:  # read by nothing that acts
            self.nets["road"] = RoadHead(encoder.visual[0].out_features, ROAD_AHEAD_SCALE).to(self.device)
        if cfg.aux_road:  # trained with the encoder by the critic's optimiser
            self.optims["critic"].add_param_group({"params": list(self.nets["road"].parameters()), "name": "road"})
        if cfg.freeze_visual:  # fitted by agents.pretrain, then fixed: the critic's gradient stops at the fusion
            for p in encoder.visual_parameters() + list(self.nets["road"].parameters()):
                p.requires_grad_(False)

    def initial_state(self):
        return None

    @torch.no_grad()
    def act(self, obs, state=None, explore: bool = False) -> tuple[np.ndarray, None]:
        """Action in [-1, 1]: the actor's (evaluation) or the executed mix with noise (training)."""
        img, vec = self._tensors(obs)
        z = self.nets["encoder"](img, vec)
        a = self.nets["actor"](z)[0].cpu().numpy()
        if not explore:
            return a, None
        a = self._explore(a)
        abar = self.nets["adversary"](z)[0].cpu().numpy() if self.cfg.adversary else None
        return robust.executed_action(a, abar, self.cfg.alpha, self.cfg.mixing, self.rng), None

    def attention_map(self) -> np.ndarray | None:
        """The latest CBAM spatial attention map (H', W') in [0, 1], or None."""
        m = getattr(self.nets["encoder"], "last_attention", None)
        return None if m is None else m[0].cpu().numpy()

    def _features(self, encoder, image, vector, augment: bool, visual: bool = False, zv=None):
        """The encoder's features (and, with ``visual``, its visual features alone: (z, z_v)); ``zv``: the image's
        visual features, already computed (the replay's cache), instead of the pixels."""
        if zv is not None:
            z = encoder.fused(zv, self.norm(vector))
            return (z, zv) if visual else z
        if image is not None and augment:
            image = random_shift(image, self.cfg.augment_shift_px, self.gen)
        return encoder.encode(image, self.norm(vector)) if visual else encoder(image, self.norm(vector))

    def _cache_visual(self, replay) -> None:
        """With fixed visual layers, let the replay keep each frame's features (``cached_shifts`` shifted variants),
        so an update runs no CNN at all. A mixed replay of recordings and rollouts keeps none (its batches carry
        pixels)."""
        cfg = self.cfg
        if cfg.freeze_visual and cfg.cached_shifts and isinstance(replay, ReplayBuffer) and replay.visual is None:
            replay.cache_visual(self._featurize, self._variants, self.nets["encoder"].visual[0].out_features)

    @property
    def _variants(self) -> int:
        """Cached variants per frame: ``cached_shifts`` shifted copies, or one unshifted without augmentation."""
        return self.cfg.cached_shifts if self.cfg.augment_shift_px else 1

    @torch.no_grad()
    def _featurize(self, images: np.ndarray) -> np.ndarray:
        """Visual features (N, K, F) of uint8 frames (N, H, W, C): K randomly shifted copies of each through the
        fixed layers (the online encoder's; the target encoder's are the same, fixed)."""
        n, k = len(images), self._variants
        x = torch.as_tensor(images, device=self.device).permute(0, 3, 1, 2).repeat_interleave(k, dim=0)
        x = random_shift(x, self.cfg.augment_shift_px, self.gen)
        enc = self.nets["encoder"]
        zv = torch.cat([enc.visual_features(chunk)[0] for chunk in x.split(256)])
        return zv.reshape(n, k, -1).cpu().numpy()

    def _hide_kinematics(self, b):
        """The batch with d and phi (the vector's entries 1 and 2) of a ``kinematics_dropout`` share of its
        samples set to the normaliser's mean (normalised: 0), in the observation and the next one alike."""
        hide = torch.rand(len(b.reward), generator=self.gen) < self.cfg.kinematics_dropout
        mean = torch.as_tensor(self.norm.mean[1:3], device=self.device)

        def hidden(v):
            v = v.clone()
            v[hide, 1:3] = mean  # d and phi (an action history after them stays)
            return v

        return b._replace(vector=hidden(b.vector), next_vector=hidden(b.next_vector))

    def _smoothness(self, b) -> torch.Tensor:
        """CAPS (Mysore et al. 2021): ``smooth_temporal |mu(s) - mu(s')|^2 + smooth_spatial |mu(s) - mu(s~)|^2``,
        batch means; s~ is s with N(0, smooth_sigma) added to its normalised vector. The features of s, s' and s~
        come from the online encoder without gradient and without augmentation (the actor reads the encoder
        detached, as everywhere), so the terms compare like with like."""
        cfg, n = self.cfg, self.nets
        with torch.no_grad():
            z = self._features(n["encoder"], b.image, b.vector, augment=False)
            pairs = []
            if cfg.smooth_temporal:
                pairs.append((cfg.smooth_temporal, self._features(n["encoder"], b.next_image, b.next_vector,
                                                                  augment=False)))
            if cfg.smooth_spatial:
                v = self.norm(b.vector)
                pairs.append((cfg.smooth_spatial, n["encoder"](b.image, v + cfg.smooth_sigma * self._caps_noise(v))))
        a = n["actor"](z)
        return sum(w * ((a - n["actor"](other)) ** 2).sum(-1).mean() for w, other in pairs)

    def update(self, replay: ReplayBuffer) -> dict[str, float]:
        cfg, n = self.cfg, self.nets
        self._cache_visual(replay)
        b = replay.sample(cfg.batch_size, self.device)
        if cfg.kinematics_dropout:
            b = self._hide_kinematics(b)
        adv = cfg.adversary
        # 1. target
        with torch.no_grad():
            z2 = self._features(n["target_encoder"], b.next_image, b.next_vector, augment=True, zv=b.next_visual)
            a2 = n["target_actor"](z2)
            abar2 = n["target_adversary"](z2) if adv else None
            q2 = robust.bootstrap_q(n["target_critic"], z2, a2, abar2, cfg.alpha, cfg.mixing)
            y = robust.td_target(b.reward, b.terminated, cfg.gamma, q2)
        # 2. critic (and encoder, unless the policy is frozen: the encoder is the actor's too)
        road = bool(cfg.aux_road) and b.aux is not None and not self.freeze_policy
        z, zv = self._features(n["encoder"], b.image, b.vector, augment=True, visual=True) if road else \
            (self._features(n["encoder"], b.image, b.vector, augment=True, zv=b.visual), None)
        q = n["critic"](z.detach() if self.freeze_policy else z, b.action)
        critic_loss = F.mse_loss(q, y)
        aux_loss = n["road"].loss(zv, b.aux) if road else None
        self._step("critic", critic_loss if aux_loss is None else critic_loss + cfg.aux_road * aux_loss)
        out = {"critic_loss": critic_loss.item(), "q": q.mean().item()}
        if aux_loss is not None:
            out["road_loss"] = aux_loss.item()
        if self.freeze_policy:
            self._update_targets()
            self.updates += 1
            return out
        # 3. actor, on the same state features as the adversary
        zd = z.detach()
        a = n["actor"](zd)
        abar = n["adversary"](zd) if adv else None
        actor_loss = robust.actor_loss(n["critic"], zd, a, abar, cfg.alpha, cfg.mixing)
        if self.anchor is not None:  # fine-tuning: stay near the recorded commands and the start policy
            with torch.no_grad():
                a0 = self.anchor["actor"](self._features(self.anchor["encoder"], b.image, b.vector, augment=False))
            actor_loss = robust.behaviour_regularised(actor_loss, a, robust.anchored_targets(b.action, a0, b.behaviour),
                                                      torch.ones_like(actor_loss), cfg.bc_alpha)
        elif b.behaviour is not None:  # fine-tuning on recorded commands: stay near them (TD3+BC)
            actor_loss = robust.behaviour_regularised(actor_loss, a, b.action, b.behaviour, cfg.bc_alpha)
        actor_loss = actor_loss.mean()
        if cfg.smooth_temporal or cfg.smooth_spatial:
            smooth = self._smoothness(b)
            actor_loss = actor_loss / actor_loss.abs().detach().clamp_min(1e-6) + smooth
            out["smoothness"] = smooth.item()
        self._step("actor", actor_loss)
        out["actor_loss"] = actor_loss.item()
        # 4. adversary
        if adv and self.updates % cfg.adversary_every == 0:
            adv_loss = robust.adversary_loss(n["critic"], zd, n["actor"](zd), n["adversary"](zd),
                                             cfg.alpha, cfg.mixing).mean()
            self._step("adversary", adv_loss)
            out["adversary_loss"] = adv_loss.item()
        # 5. targets
        self._update_targets()
        self.updates += 1
        return out
