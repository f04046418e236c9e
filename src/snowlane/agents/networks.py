"""Encoders and heads: MLP, the paper's recurrent unit (or GRU/LSTM), and CNN + CBAM spatial attention."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def mlp(inp: int, hidden: tuple[int, ...], out: int, layer_norm: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers.append(nn.Linear(inp, h))
        if layer_norm:
            layers.append(nn.LayerNorm(h))
        layers.append(nn.ReLU())
        inp = h
    layers.append(nn.Linear(inp, out))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy head: features -> tanh action in [-1, 1]."""

    def __init__(self, feat: int, action_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(feat, hidden, action_dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(z))


class Critic(nn.Module):
    """Q(features, action), LayerNorm hidden layers (Tessler et al.)."""

    def __init__(self, feat: int, action_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(feat + action_dim, hidden, 1, layer_norm=True)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, a], dim=-1)).squeeze(-1)


class VectorEncoder(nn.Module):
    """Normalised vector observation, passed through (features = the vector)."""

    def __init__(self, dim: int):
        super().__init__()
        self.out_dim = dim

    def forward(self, image, vector):
        return vector


class SpatialAttention(nn.Module):
    """CBAM spatial attention: M_s = sigmoid(conv7x7([mean_c F; max_c F])), F' = F * M_s."""

    def __init__(self, kernel: int = 7):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def forward(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pooled = torch.cat([f.mean(dim=1, keepdim=True), f.amax(dim=1, keepdim=True)], dim=1)
        m = torch.sigmoid(self.conv(pooled))
        return f * m, m.squeeze(1)


class ChannelAttention(nn.Module):
    """CBAM channel attention (optional): M_c = sigmoid(MLP(avgpool F) + MLP(maxpool F))."""

    def __init__(self, channels: int, reduction: int = 4):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(channels, max(channels // reduction, 1)), nn.ReLU(),
                                 nn.Linear(max(channels // reduction, 1), channels))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        w = torch.sigmoid(self.mlp(f.mean(dim=(2, 3))) + self.mlp(f.amax(dim=(2, 3))))
        return f * w[:, :, None, None]


class CNNAttentionEncoder(nn.Module):
    """AR-CADPG: CNN -> (channel) spatial attention -> z_v = FC(flatten F'); z_k = FC([v, d, phi]);
    z = FC([z_v, z_k]). ``last_attention`` keeps the latest map (B, H', W') for the logs."""

    def __init__(self, image_shape: tuple[int, int, int], vector_dim: int, channels: int = 32,
                 visual_dim: int = 128, kin_dim: int = 32, out_dim: int = 128, channel_attention: bool = False):
        super().__init__()
        h, w, c = image_shape
        self.cnn = nn.Sequential(
            nn.Conv2d(c, 16, 5, stride=2), nn.ReLU(),
            nn.Conv2d(16, channels, 3, stride=2), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=2), nn.ReLU())
        self.channel = ChannelAttention(channels) if channel_attention else None
        self.spatial = SpatialAttention()
        with torch.no_grad():
            fh, fw = self.cnn(torch.zeros(1, c, h, w)).shape[2:]
        self.feature_shape = (channels, fh, fw)
        self.visual = nn.Sequential(nn.Linear(channels * fh * fw, visual_dim), nn.LayerNorm(visual_dim), nn.Tanh())
        self.kin = nn.Sequential(nn.Linear(vector_dim, kin_dim), nn.ReLU()) if vector_dim else None
        self.fuse = nn.Sequential(nn.Linear(visual_dim + (kin_dim if vector_dim else 0), out_dim), nn.ReLU())
        self.out_dim = out_dim
        self.last_attention: torch.Tensor | None = None

    def forward(self, image: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        return self.encode(image, vector)[0]

    def encode(self, image: torch.Tensor, vector: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(z, z_v): the fused features, and the visual ones alone (what an auxiliary head reads)."""
        zv, m = self.visual_features(image)
        self.last_attention = m.detach()
        return self.fused(zv, vector), zv

    def fused(self, zv: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        """The fused features of visual features ``zv`` (from :meth:`visual_features`) and the vector."""
        return self.fuse(torch.cat([zv, self.kin(vector)], dim=-1) if self.kin is not None else zv)

    def visual_parameters(self) -> list[nn.Parameter]:
        """The layers between the pixels and z_v: the CNN, the attention and the visual layer (what road pretraining
        fits and ``AgentConfig.freeze_visual`` then fixes)."""
        parts = [self.cnn, self.spatial, self.visual] + ([self.channel] if self.channel is not None else [])
        return [p for m in parts for p in m.parameters()]

    def visual_features(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_v, attention map) of images (B, C, H, W) in 0..255, uint8 or float."""
        f = self.cnn(image.float() / 255.0)
        if self.channel is not None:
            f = self.channel(f)
        f, m = self.spatial(f)
        return self.visual(f.flatten(1)), m


class RoadHead(nn.Module):
    """An auxiliary head: the road a frame shows (``contract.observation.ROAD_AHEAD_NAMES``) from the image's
    visual features alone, so that the encoder must learn to see the lane (Jaderberg et al. 2017's auxiliary
    tasks; the kinematics cannot answer it for the image). Its loss is a Huber loss in each target's fixed unit
    (``scale``): a fixed unit, not one fitted to a warm-up whose straights show little of the curves to come, and
    Huber, so the few frames at a route's end or a junction's tightest turn do not drown the critic's loss."""

    def __init__(self, feat: int, scale):
        super().__init__()
        self.net = nn.Linear(feat, len(scale))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))

    def loss(self, zv: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Mean Huber loss (beta 1 unit) over the rows that have targets (0 when none has)."""
        ok = ~torch.isnan(targets).any(dim=1)
        if not ok.any():
            return zv.sum() * 0.0
        return F.smooth_l1_loss(self.net(zv[ok]), targets[ok] / self.scale)

    def forward(self, zv: torch.Tensor) -> torch.Tensor:
        """The predicted targets, in their own units."""
        return self.net(zv) * self.scale


class RecurrentEncoder(nn.Module):
    """A recurrent layer over observation sequences.

    ``cell="elman"`` is the paper's unit h_t = tanh(W_h h_{t-1} + W_o o_t + b) (PyTorch's
    ``nn.RNN`` with tanh: its two bias vectors sum to the paper's one); 'gru' and 'lstm' are
    options. The state is a tensor (1, B, H), or a pair of them for the LSTM.
    """

    def __init__(self, inp: int, hidden: int = 64, cell: str = "elman"):
        super().__init__()
        layers = {"elman": lambda: nn.RNN(inp, hidden, nonlinearity="tanh", batch_first=True),
                  "gru": lambda: nn.GRU(inp, hidden, batch_first=True),
                  "lstm": lambda: nn.LSTM(inp, hidden, batch_first=True)}
        if cell not in layers:
            raise ValueError(f"unknown recurrent cell {cell!r}: use 'elman', 'gru' or 'lstm'")
        self.rnn = layers[cell]()
        self.kind = cell
        self.hidden = hidden
        self.out_dim = hidden

    def initial_state(self, batch: int, device=None):
        z = torch.zeros(1, batch, self.hidden, device=device)
        return (z, z.clone()) if self.kind == "lstm" else z

    def step(self, o: torch.Tensor, state):
        """One observation (B, D) -> features (B, H), next state."""
        out, state = self.rnn(o[:, None], state)
        return out[:, 0], state

    def forward(self, seq: torch.Tensor, state=None):
        """seq (B, T, D) -> features (B, T, H), final state (zeros when ``state`` is None)."""
        if state is None:
            state = self.initial_state(seq.shape[0], seq.device)
        return self.rnn(seq, state)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def conv_flops(encoder: CNNAttentionEncoder, image_shape: tuple[int, int, int]) -> int:
    """Multiply-accumulates x 2 of one frame through the CNN, attention and FC layers."""
    flops = 0
    hooks = []

    def conv_hook(m, inp, out):
        nonlocal flops
        flops += 2 * out.numel() * m.in_channels * m.kernel_size[0] * m.kernel_size[1] // m.groups

    def lin_hook(m, inp, out):
        nonlocal flops
        flops += 2 * m.in_features * m.out_features

    for m in encoder.modules():
        if isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(lin_hook))
    h, w, c = image_shape
    with torch.no_grad():
        vec = torch.zeros(1, encoder.kin[0].in_features) if encoder.kin is not None else torch.zeros(1, 0)
        encoder(torch.zeros(1, c, h, w, dtype=torch.uint8), vec)
    for hk in hooks:
        hk.remove()
    return flops
