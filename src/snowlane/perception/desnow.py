"""Desnowing: a Nano-sized multi-scale dense network in the spirit of DDMSNet, its training and scores.

DDMSNet (Zhang et al. 2021) is a coarse grid of residual dense blocks at three scales followed by
frozen semantic (DeepLabV3+) and depth priors and a fine multi-scale stage. The priors alone are
~10^8 parameters, far too big for a Jetson Nano, so they are left out: this is the coarse grid
only, three scales (16/32/64 channels), an encoder column and a decoder column of residual dense
blocks, predicting the snow layer that is subtracted from the input.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from snowlane.contract.files import load_torch, state_dict_error
from snowlane.perception.figures import RunLog, desnow_grid

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "desnow.pt"
"""Trained by ``snowlane perception train desnow`` (see README); loaded with ``weights_only=True``."""


class ResidualDenseBlock(nn.Module):
    def __init__(self, ch: int, growth: int = 16, layers: int = 3):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(ch + i * growth, growth, 3, padding=1) for i in range(layers))
        self.fuse = nn.Conv2d(ch + layers * growth, ch, 1)

    def forward(self, x):
        feats = [x]
        for conv in self.convs:
            feats.append(F.relu(conv(torch.cat(feats, 1))))
        return x + self.fuse(torch.cat(feats, 1))


class DesnowNet(nn.Module):
    """3 scales x (encoder RDB, decoder RDB), skip connections; output = input - predicted snow."""

    def __init__(self, widths: tuple[int, int, int] = (16, 32, 64)):
        super().__init__()
        w0, w1, w2 = widths
        self.head = nn.Conv2d(3, w0, 3, padding=1)
        self.enc0, self.enc1, self.enc2 = ResidualDenseBlock(w0), ResidualDenseBlock(w1), ResidualDenseBlock(w2)
        self.down1, self.down2 = nn.Conv2d(w0, w1, 3, stride=2, padding=1), nn.Conv2d(w1, w2, 3, stride=2, padding=1)
        self.up2, self.up1 = nn.Conv2d(w2, w1, 3, padding=1), nn.Conv2d(w1, w0, 3, padding=1)
        self.dec1, self.dec0 = ResidualDenseBlock(w1), ResidualDenseBlock(w0)
        self.tail = nn.Conv2d(w0, 3, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 3, H, W) in [0, 1], H and W divisible by 4 -> desnowed image in [0, 1]."""
        f0 = self.enc0(self.head(x))
        f1 = self.enc1(F.relu(self.down1(f0)))
        f2 = self.enc2(F.relu(self.down2(f1)))
        g1 = self.dec1(f1 + F.relu(self.up2(F.interpolate(f2, size=f1.shape[2:], mode="bilinear", align_corners=False))))
        g0 = self.dec0(f0 + F.relu(self.up1(F.interpolate(g1, size=f0.shape[2:], mode="bilinear", align_corners=False))))
        return torch.clamp(x - self.tail(g0), 0.0, 1.0)


def flops(model: nn.Module, size: int) -> int:
    """Multiply-accumulates x 2 of one size x size frame."""
    total = 0

    def hook(m, inp, out):
        nonlocal total
        total += 2 * out.numel() * m.in_channels * m.kernel_size[0] * m.kernel_size[1]

    hooks = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        model(torch.zeros(1, 3, size, size))
    for h in hooks:
        h.remove()
    return total


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM over channels (Gaussian window 11, sigma 1.5; Wang et al. 2004 constants)."""
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    vals = []
    for ch in range(a.shape[2]):
        x, y = a[..., ch].astype(np.float64), b[..., ch].astype(np.float64)
        blur = lambda im: cv2.GaussianBlur(im, (11, 11), 1.5)  # noqa: E731
        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(m[5:-5, 5:-5].mean())
    return float(np.mean(vals))


def load_pairs(dataset: str | Path, split: str, snowy_only: bool = True):
    root = Path(dataset)
    if not (root / "labels.csv").exists():
        raise ValueError(f"{root}: not a perception dataset (no labels.csv); make one with 'snowlane perception dataset'")
    rows = [r for r in csv.DictReader(open(root / "labels.csv")) if r["split"] == split
            and (r["snow"] != "none" or not snowy_only)]
    read = lambda rel: cv2.cvtColor(cv2.imread(str(root / rel)), cv2.COLOR_BGR2RGB)  # noqa: E731
    return np.stack([read(r["snowy"]) for r in rows]), np.stack([read(r["clean"]) for r in rows]), rows


@dataclass(frozen=True)
class DesnowTrainConfig:
    """Arguments of ``snowlane perception train desnow``."""

    dataset: str = "runs/perception/dataset"
    """Dataset folder from 'snowlane perception dataset'."""
    out: str = "runs/perception/desnow"
    """Output folder."""
    steps: int = 3000
    """Gradient steps."""
    batch: int = 16
    """Crops per step."""
    crop: int = 64
    """Training crop side (px, divisible by 4)."""
    lr: float = 1e-3
    """Adam learning rate."""
    seed: int = 0
    """Seed of init and crops."""
    eval_every: int = 500
    """Validation PSNR every this many steps."""


def train_desnow(cfg: DesnowTrainConfig, progress: bool = True) -> dict:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    xs, ys, _ = load_pairs(cfg.dataset, "train")
    vx, vy, _ = load_pairs(cfg.dataset, "val")
    model = DesnowNet()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)

    log = RunLog(out, cfg.steps, "desnow", progress)
    t0, best = time.time(), -math.inf
    for step in range(1, cfg.steps + 1):
        i = rng.integers(len(xs), size=cfg.batch)
        r0 = rng.integers(0, xs.shape[1] - cfg.crop + 1, size=cfg.batch)
        c0 = rng.integers(0, xs.shape[2] - cfg.crop + 1, size=cfg.batch)
        crop = lambda a: np.stack([a[k, r:r + cfg.crop, c:c + cfg.crop] for k, r, c in zip(i, r0, c0)])  # noqa
        x = torch.as_tensor(crop(xs)).permute(0, 3, 1, 2).float() / 255.0
        y = torch.as_tensor(crop(ys)).permute(0, 3, 1, 2).float() / 255.0
        loss = F.l1_loss(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        row = {"step": step, "loss": loss.item()}
        if step % cfg.eval_every == 0 or step == cfg.steps:
            row["val_psnr"] = evaluate(model, vx[:64], vy[:64])["psnr_desnowed"]
            if row["val_psnr"] > best:
                best = row["val_psnr"]
                torch.save(model.state_dict(), out / "desnow.pt")
        log.row(row)
    log.finish(cfg, "desnowing network", "val_psnr")
    model = load_desnow(out / "desnow.pt")
    with torch.no_grad():
        pred = (model(torch.as_tensor(vx[:4]).permute(0, 3, 1, 2).float() / 255.0).permute(0, 2, 3, 1).numpy()
                * 255.0 + 0.5).astype(np.uint8)
    desnow_grid(vx[:4], pred, vy[:4], out / "samples.png")
    return {"out": str(out), "wall_s": round(time.time() - t0, 1), "best_val_psnr": best}


@torch.no_grad()
def evaluate(model: nn.Module, snowy: np.ndarray, clean: np.ndarray) -> dict:
    model.eval()
    outs = []
    for k in range(0, len(snowy), 32):
        x = torch.as_tensor(snowy[k:k + 32]).permute(0, 3, 1, 2).float() / 255.0
        outs.append((model(x).permute(0, 2, 3, 1).numpy() * 255.0 + 0.5).astype(np.uint8))
    model.train()
    pred = np.concatenate(outs)
    return {"psnr_snowy": float(np.mean([psnr(a, b) for a, b in zip(snowy, clean)])),
            "psnr_desnowed": float(np.mean([psnr(a, b) for a, b in zip(pred, clean)])),
            "ssim_snowy": float(np.mean([ssim(a, b) for a, b in zip(snowy, clean)])),
            "ssim_desnowed": float(np.mean([ssim(a, b) for a, b in zip(pred, clean)])),
            "images": len(snowy)}


def load_desnow(path: str | Path) -> DesnowNet:
    model = DesnowNet()
    try:
        model.load_state_dict(load_torch(path, "desnowing weights"))
    except (RuntimeError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: not desnowing weights ({state_dict_error(e)})") from None
    model.eval()
    return model
