"""One config for the four controllers; the variants are parameters (STYLE: no class towers).

* ``ddpg``: vector encoder, no adversary.
* ``ar-ddpg``: DDPG with an adversary and action-robust mixing (alpha = 0.1).
* ``ar-rdpg``: AR-DDPG with a recurrent encoder (the paper's tanh unit) and sequence replay.
* ``ar-cadpg``: AR-DDPG with a CNN + CBAM spatial-attention encoder on the camera image.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from snowlane.agents.robust import MIXINGS

ALGORITHMS = ("ddpg", "ar-ddpg", "ar-rdpg", "ar-cadpg")


@dataclass(frozen=True)
class AgentConfig:
    algo: str = "ddpg"
    """Name of the variant (one of ALGORITHMS)."""
    adversary: bool = False
    """Train an adversary policy and mix its action in."""
    mixing: str = "nr"
    """'nr' (noisy robust: mixed action) or 'pr' (probabilistic robust: adversary acts w.p. alpha)."""
    alpha: float = 0.1
    """Adversary strength (paper Table I)."""
    adversary_every: int = 1
    """Agent updates per adversary update (Tessler: 1 for NR, 10 for PR)."""
    encoder: str = "vector"
    """'vector', 'recurrent' or 'cnn-attention'."""
    recurrent_cell: str = "elman"
    """'elman' (the paper's h = tanh(W_h h + W_o o + b)), 'gru' or 'lstm'."""
    recurrent_hidden: int = 64
    """Recurrent state size."""
    sequence_length: int = 16
    """Steps per replayed window that get gradients."""
    burn_in: int = 8
    """Steps before each window that only warm up the hidden state (no gradient)."""
    channel_attention: bool = False
    """Add CBAM channel attention before the spatial attention."""
    augment_shift_px: int = 4
    """Random-shift augmentation of replayed images (pixels, 0 = off)."""
    kinematics_dropout: float = 0.0
    """Image encoder: the share of replayed samples whose kinematics after the speed (the twin's d and phi) are
    hidden in every update — set to the normaliser's mean, the same in both of the sample's observations — so
    that the camera has to carry where the lane is (0: off; acting always sees them)."""
    smooth_temporal: float = 0.0
    """CAPS (Mysore et al. 2021): weight of the temporal smoothness term ``|mu(s) - mu(s')|^2`` in the actor's loss,
    consecutive observations asking for alike actions (0: off). With either CAPS term on, the Q term is scaled by its
    mean magnitude (as TD3+BC's lambda), so the weights read the same whatever the reward's scale."""
    smooth_spatial: float = 0.0
    """CAPS: weight of the spatial term ``|mu(s) - mu(s~)|^2``, ``s~`` the observation's vector with Gaussian noise of
    ``smooth_sigma`` (in the normaliser's standard deviations) added: an input error of that size moves the action
    little (perceived d and phi are the true ones plus such errors). 0: off."""
    smooth_sigma: float = 0.1
    """CAPS: the spatial term's noise, in standard deviations of each normalised entry."""
    aux_road: float = 0.0
    """Image encoder: weight of an auxiliary loss beside the critic's (``networks.RoadHead``): predict from the visual
    features alone the road the frame shows (the centreline's offsets ahead and the curvature ahead, the twin's truth in
    training only), so the camera learns what the kinematics do not say (0: off)."""
    freeze_visual: bool = False
    """Image encoder: the CNN, its attention and the visual layer are fixed in every update (fitted beforehand to the
    road the frames show: ``snowlane train --pretrain-road``, ``agents.pretrain``); the critic trains the kinematics
    and fusion layers only."""
    cached_shifts: int = 4
    """With ``freeze_visual``: each replayed frame's visual features are computed once, for this many random shifts of
    it (``augment_shift_px``; one variant when that is 0), and reused by every update that draws the frame — fixed
    layers give the same features every time (``ReplayBuffer.cache_visual``). 0: recompute them from the pixels in
    every update, with a fresh shift each time."""
    action_history: int = 0
    """Past commands the policy reads beside its observation (agent units, newest first; 0: none). The env's
    observation is extended by ``agents.common.ActionHistoryObservation`` in training and by the policy itself
    when it drives (``agents.registry.Policy``), so the car sends its own last commands as it would."""
    gamma: float = 0.95
    """Discount (paper Table I)."""
    actor_lr: float = 2e-5
    """Actor and adversary learning rate (paper Table I)."""
    critic_lr: float = 2e-4
    """Critic learning rate (paper Table I)."""
    tau: float = 0.005
    """Polyak factor of the target networks."""
    batch_size: int = 128
    """Transitions (or windows, recurrent) per update."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layers of actor, adversary and critic heads."""
    noise: str = "gaussian"
    """Exploration noise: 'gaussian' or 'ou' (Ornstein-Uhlenbeck, theta 0.15)."""
    noise_sigma: float = 0.1
    """Exploration noise scale (in the [-1, 1] action units)."""
    grad_clip: float = 10.0
    """Gradient-norm clip of every update."""
    bc_alpha: float = 2.5
    """Behaviour regularisation (TD3+BC, Fujimoto & Gu 2021), used only on batches that carry recorded commands
    (fine-tuning): the actor maximises lambda Q - (pi(s) - a)^2 on them, lambda = bc_alpha / mean |Q|."""

    def observation_mode(self) -> str:
        """The snowlane observation the encoder reads: 'image' for the CNN, else the state vector."""
        return "image" if self.encoder == "cnn-attention" else "state"

    def validate(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}: choose one of {', '.join(ALGORITHMS)}")
        if self.mixing not in MIXINGS:
            raise ValueError(f"mixing must be one of {MIXINGS}, got {self.mixing!r}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if self.encoder not in ("vector", "recurrent", "cnn-attention"):
            raise ValueError(f"unknown encoder {self.encoder!r}")
        if self.adversary_every < 1 or self.batch_size < 1 or self.sequence_length < 1 or self.burn_in < 0:
            raise ValueError("adversary_every, batch_size and sequence_length must be >= 1, burn_in >= 0")
        if not 0.0 <= self.kinematics_dropout <= 1.0:
            raise ValueError(f"kinematics_dropout must be in [0, 1], got {self.kinematics_dropout}")
        if self.kinematics_dropout and self.encoder != "cnn-attention":
            raise ValueError("kinematics_dropout hides kinematics from an image encoder; "
                             f"the {self.encoder!r} encoder reads no image")
        if min(self.smooth_temporal, self.smooth_spatial) < 0 or self.smooth_sigma <= 0:
            raise ValueError("smooth_temporal and smooth_spatial must be >= 0 and smooth_sigma > 0, got "
                             f"{self.smooth_temporal}, {self.smooth_spatial}, {self.smooth_sigma}")
        if self.aux_road < 0:
            raise ValueError(f"aux_road must be >= 0, got {self.aux_road}")
        if self.aux_road and self.encoder != "cnn-attention":
            raise ValueError(f"aux_road trains an image encoder; the {self.encoder!r} encoder reads no image")
        if self.freeze_visual and self.encoder != "cnn-attention":
            raise ValueError(f"freeze_visual fixes an image encoder's layers; the {self.encoder!r} encoder has none")
        if self.freeze_visual and self.aux_road:
            raise ValueError("aux_road trains the visual layers that freeze_visual fixes: use one or the other")
        if not 0 <= self.cached_shifts <= 64:
            raise ValueError(f"cached_shifts must be in [0, 64] variants per frame, got {self.cached_shifts}")
        if not 0 <= self.action_history <= 32:
            raise ValueError(f"action_history must be in [0, 32] steps, got {self.action_history}")
        if not 0 < self.gamma < 1 or not 0 < self.tau <= 1:
            raise ValueError("gamma must be in (0, 1) and tau in (0, 1]")


PRESETS = {
    "ddpg": AgentConfig(algo="ddpg"),
    "ar-ddpg": AgentConfig(algo="ar-ddpg", adversary=True),
    "ar-rdpg": AgentConfig(algo="ar-rdpg", adversary=True, encoder="recurrent", batch_size=16),
    "ar-cadpg": AgentConfig(algo="ar-cadpg", adversary=True, encoder="cnn-attention", batch_size=64),
}


def preset(algo: str, **overrides) -> AgentConfig:
    if algo not in PRESETS:
        raise ValueError(f"unknown algorithm {algo!r}: choose one of {', '.join(ALGORITHMS)}")
    cfg = dataclasses.replace(PRESETS[algo], **overrides)
    cfg.validate()
    return cfg
