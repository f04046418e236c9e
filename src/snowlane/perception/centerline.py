"""The centreline DCNN (paper Fig. 2): convolution and fusion layers, then fully connected layers
regressing the vehicle-frame cubic ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3``.

Four stride-2 convolution stages; the fusion layer pools the last three stages to a common 4x4
grid, concatenates them and mixes them with a 1x1 convolution, so near-field detail (stage 2)
and far-field context (stage 4) both reach the fully connected head. The head predicts the
coefficients standardised by the training labels' mean and standard deviation (kept in the
checkpoint), because their scales differ by two orders of magnitude (c0 ~ cm, c3 ~ m^-2).

The loss is a Huber loss on the standardised coefficients plus the squared lateral offset error
at 0, 0.25, ..., 1.0 m ahead (in units of 2 cm), which weights the coefficients by what they do
to the lane the controller sees.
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
from snowlane.perception.desnow import SHIPPED_WEIGHTS as DESNOW
from snowlane.perception.desnow import load_desnow
from snowlane.perception.figures import RunLog
from snowlane.perception.views import random_shifted_views

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "centerline.pt"
"""Trained by ``snowlane perception train centerline`` (see README); loaded with ``weights_only=True``."""

OFFSETS_M = (0.0, 0.5, 1.0)
"""Distances ahead (m, car scale) at which the lateral offset error is reported."""
_LOSS_X = torch.linspace(0.0, 1.0, 5)
_POW = torch.arange(4, dtype=torch.float32)


def lateral_offsets(coef: np.ndarray, xs=OFFSETS_M) -> np.ndarray:
    """(N, 4) coefficients -> (N, len(xs)) lateral position of the centreline at each x (m)."""
    xs = np.asarray(xs, np.float64)
    return np.asarray(coef, np.float64) @ (xs[None, :] ** np.arange(4)[:, None])


def pose_from_coefficients(coef) -> tuple[float, float]:
    """(d, phi) of the car relative to the centreline cubic, as the paper derives them.

    The cubic's slope at the car gives the heading error, phi = -atan(c1) (the lane turns by
    atan(c1) relative to the car's heading); the car's distance from the line through (0, c0)
    with that slope gives the lateral error, d = -c0 cos(phi). Signs follow the twin: d > 0 left
    of the centreline, phi > 0 turned left of it.
    """
    c0, c1 = float(coef[0]), float(coef[1])
    phi = -math.atan(c1)
    return -c0 * math.cos(phi), phi


class ConvStage(nn.Sequential):
    def __init__(self, cin: int, cout: int):
        super().__init__(nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class CenterlineNet(nn.Module):
    """Image (B, 3, H, W) in [0, 1] -> coefficients (B, 4) in metres."""

    def __init__(self, widths: tuple[int, int, int, int] = (16, 32, 48, 64), fused: int = 48, hidden: int = 128,
                 input_size: int = 128):
        super().__init__()
        w = widths
        self.stages = nn.ModuleList(ConvStage(cin, cout) for cin, cout in zip((3,) + w[:-1], w))
        self.fuse = nn.Sequential(nn.Conv2d(sum(w[1:]), fused, 1), nn.BatchNorm2d(fused), nn.ReLU(inplace=True))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(fused * 16, hidden), nn.ReLU(inplace=True),
                                  nn.Dropout(0.1), nn.Linear(hidden, 4))
        self.register_buffer("label_mean", torch.zeros(4))
        self.register_buffer("label_std", torch.ones(4))
        self.register_buffer("input_hw", torch.tensor([input_size, input_size]))

    def standardized(self, x: torch.Tensor) -> torch.Tensor:
        feats = []
        for k, stage in enumerate(self.stages):
            x = stage(x)
            if k >= 1:
                feats.append(F.adaptive_avg_pool2d(x, 4))
        return self.head(self.fuse(torch.cat(feats, 1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.standardized(x) * self.label_std + self.label_mean


def loss_fn(model: CenterlineNet, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    z = model.standardized(x)
    coef_loss = F.smooth_l1_loss(z, (target - model.label_mean) / model.label_std)
    pred = z * model.label_std + model.label_mean
    basis = _LOSS_X[None, :] ** _POW[:, None]  # (4, 5)
    offset_loss = (((pred - target) @ basis) / 0.02).pow(2).mean()
    return coef_loss + offset_loss


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float in [0, 1]."""
    return torch.as_tensor(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0


def load_split(dataset: str | Path, split: str):
    """Images (the camera frame: snowy, or sunny), their ground-truth coefficients and rows."""
    root = Path(dataset)
    if not (root / "labels.csv").exists():
        raise ValueError(f"{root}: not a perception dataset (no labels.csv); make one with 'snowlane perception dataset'")
    with open(root / "labels.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["split"] == split]
    if not rows:
        raise ValueError(f"{root}: no {split!r} samples")
    if "hidden_in_view" not in rows[0]:
        raise ValueError(f"{root}: made by an older generator (no hidden_in_view column); regenerate it")
    images = []
    for r in rows:
        im = cv2.imread(str(root / r["snowy"]))
        if im is None:
            raise ValueError(f"{root / r['snowy']}: missing or unreadable image")
        images.append(cv2.cvtColor(im, cv2.COLOR_BGR2RGB))
    coef = np.array([[float(r[f"c{i}"]) for i in range(4)] for r in rows], np.float32)
    return np.stack(images), coef, rows


def category(row: dict) -> str:
    if row["snow"] == "none":
        return "sunny"
    return "snowy_hidden" if int(row["hidden_in_view"]) > 0 else "snowy"


@torch.no_grad()
def desnow_all(desnow: nn.Module, images: np.ndarray, batch: int = 32) -> np.ndarray:
    desnow.eval()
    out = [(desnow(to_tensor(images[k:k + batch])).permute(0, 2, 3, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
           for k in range(0, len(images), batch)]
    return np.concatenate(out)


@torch.no_grad()
def predict(model: CenterlineNet, images: np.ndarray, batch: int = 64) -> np.ndarray:
    was = model.training
    model.eval()
    out = np.concatenate([model(to_tensor(images[k:k + batch])).numpy() for k in range(0, len(images), batch)])
    model.train(was)
    return out


def _bootstrap_rmse(err: np.ndarray, rng: np.random.Generator, n: int = 1000) -> list[float]:
    idx = rng.integers(len(err), size=(n, len(err)))
    boots = np.sqrt(np.mean(err[idx] ** 2, axis=1))
    return [float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))]


def scores(pred: np.ndarray, truth: np.ndarray, rows: list[dict] | None = None, seed: int = 0) -> dict:
    """Per-coefficient RMSE and lateral offset RMSE (with bootstrap 95 % CI over frames)."""
    rng = np.random.default_rng(seed)
    res = {"frames": int(len(pred)),
           "rmse": {f"c{i}": float(np.sqrt(np.mean((pred[:, i] - truth[:, i]) ** 2))) for i in range(4)}}
    off = lateral_offsets(pred) - lateral_offsets(truth)
    res["offset_rmse_m"] = {f"{x:g}": float(np.sqrt(np.mean(off[:, k] ** 2))) for k, x in enumerate(OFFSETS_M)}
    res["offset_ci95_m"] = {f"{x:g}": _bootstrap_rmse(off[:, k], rng) for k, x in enumerate(OFFSETS_M)}
    res["offset_median_abs_m"] = {f"{x:g}": float(np.median(np.abs(off[:, k]))) for k, x in enumerate(OFFSETS_M)}
    res["offset_p95_abs_m"] = {f"{x:g}": float(np.percentile(np.abs(off[:, k]), 95)) for k, x in enumerate(OFFSETS_M)}
    if rows is not None:
        dp = np.array([pose_from_coefficients(c) for c in pred])
        truth_dp = np.array([[float(r["d"]), float(r["phi"])] for r in rows])
        res["d_rmse_m"] = float(np.sqrt(np.mean((dp[:, 0] - truth_dp[:, 0]) ** 2)))
        res["phi_rmse_rad"] = float(np.sqrt(np.mean((dp[:, 1] - truth_dp[:, 1]) ** 2)))
    return res


@dataclass(frozen=True)
class CenterlineTrainConfig:
    """Arguments of ``snowlane perception train centerline``."""

    dataset: str = "runs/perception/dataset"
    """Dataset folder from 'snowlane perception dataset'."""
    out: str = "runs/perception/centerline"
    """Output folder."""
    desnow_weights: str = ""
    """Desnowing weights used to make the desnowed copies of the images (default: the shipped ones)."""
    inputs: str = "both"
    """Training images: 'raw' (camera frames), 'desnowed' (after the desnowing net) or 'both'."""
    steps: int = 4000
    """Gradient steps."""
    batch: int = 32
    """Images per step."""
    lr: float = 2e-3
    """AdamW learning rate (cosine decay)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    seed: int = 0
    """Seed of init, batches and augmentation."""
    eval_every: int = 250
    """Validation offset RMSE every this many steps (the best checkpoint is kept)."""
    shift_m: float = 0.0
    """Half of each batch re-seen from a car up to this far (m) beside and ``shift_yaw_rad`` turned from where the
    frame was taken, its labels moved with it (``perception/views.py``), and the validation
    frames scored as they are and moved (a fixed draw): a wandering driver stays near the centre and nearly parallel
    to the road, so a net trained on its frames alone reads offsets and heading errors short (0: off)."""
    shift_yaw_rad: float = 0.12
    """Largest turn of a moved view (rad)."""

    def validate(self) -> None:
        if self.inputs not in ("raw", "desnowed", "both"):
            raise ValueError(f"inputs must be 'raw', 'desnowed' or 'both', got {self.inputs!r}")
        if self.steps < 1 or self.batch < 2 or self.eval_every < 1:
            raise ValueError("steps and eval_every must be >= 1 and batch >= 2")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if not (0 <= self.shift_m <= 0.2 and 0 <= self.shift_yaw_rad <= 0.3):
            raise ValueError(f"shift_m must be in [0, 0.2] m and shift_yaw_rad in [0, 0.3] rad, "
                             f"not {self.shift_m} and {self.shift_yaw_rad}")


def _augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Brightness, contrast and per-channel colour jitter (labels unchanged: no geometric change)."""
    b = x.shape[0]
    gain = 1.0 + 0.25 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5) * 2
    tint = 1.0 + 0.05 * (torch.rand(b, 3, 1, 1, generator=gen) - 0.5) * 2
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    contrast = 1.0 + 0.2 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5) * 2
    return torch.clamp(((x - mean) * contrast + mean) * gain * tint, 0.0, 1.0)


def _desnow_model(path: str):

    return load_desnow(path or DESNOW)


def train_centerline(cfg: CenterlineTrainConfig, progress: bool = True) -> dict:
    cfg.validate()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    xs, ys, _ = load_split(cfg.dataset, "train")
    vx, vy, _ = load_split(cfg.dataset, "val")
    if cfg.inputs != "raw":
        desnow = _desnow_model(cfg.desnow_weights)
        dxs, vx = desnow_all(desnow, xs), desnow_all(desnow, vx)
        pool = np.concatenate([xs, dxs]) if cfg.inputs == "both" else dxs
        labels = np.concatenate([ys, ys]) if cfg.inputs == "both" else ys
    else:
        pool, labels = xs, ys
    if cfg.shift_m > 0:  # the validation frames as they are, then each moved by a fixed draw
        mx, my = random_shifted_views(vx, vy, np.random.default_rng(cfg.seed + 1), cfg.shift_m, cfg.shift_yaw_rad)
        vx, vy = np.concatenate([vx, mx]), np.concatenate([vy, my])
    model = CenterlineNet(input_size=xs.shape[1])
    model.label_mean.copy_(torch.as_tensor(ys.mean(0)))
    model.label_std.copy_(torch.as_tensor(ys.std(0) + 1e-6))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.1)

    log = RunLog(out, cfg.steps, "centerline", progress)
    best, t0 = math.inf, time.time()
    for step in range(1, cfg.steps + 1):
        i = rng.integers(len(pool), size=cfg.batch)
        xb, yb = pool[i], labels[i]
        if cfg.shift_m > 0:
            m = cfg.batch // 2
            xb[:m], yb[:m] = random_shifted_views(xb[:m], yb[:m], rng, cfg.shift_m, cfg.shift_yaw_rad)
        loss = loss_fn(model, _augment(to_tensor(xb), gen), torch.as_tensor(yb))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        row = {"step": step, "loss": loss.item()}
        if step % cfg.eval_every == 0 or step == cfg.steps:
            val = scores(predict(model, vx), vy)
            row["val_loss"] = _eval_loss(model, vx, vy)
            row["val_offset_rmse_m"] = float(np.mean(list(val["offset_rmse_m"].values())))
            if row["val_offset_rmse_m"] < best:
                best = row["val_offset_rmse_m"]
                torch.save(model.state_dict(), out / "centerline.pt")
        log.row(row)
    log.finish(cfg, "centreline DCNN", "val_loss")
    return {"out": str(out), "wall_s": round(time.time() - t0, 1), "best_val_offset_rmse_m": best}


@torch.no_grad()
def _eval_loss(model: CenterlineNet, images: np.ndarray, coef: np.ndarray) -> float:
    was = model.training
    model.eval()
    total = sum(loss_fn(model, to_tensor(images[k:k + 64]), torch.as_tensor(coef[k:k + 64])).item() * len(images[k:k + 64])
                for k in range(0, len(images), 64))
    model.train(was)
    return total / len(images)


def load_centerline(path: str | Path) -> CenterlineNet:
    state = load_torch(path, "centreline weights")
    model = CenterlineNet()
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: not centreline DCNN weights ({state_dict_error(e)})") from None
    model.eval()
    return model


def evaluate_centerline(model: CenterlineNet, desnow: nn.Module, dataset: str | Path, split: str = "test") -> dict:
    """Scores per test category (sunny, snowy, snowy with markers hidden), without and with desnowing."""
    images, coef, rows = load_split(dataset, split)
    cleaned = desnow_all(desnow, images)
    cats = np.array([category(r) for r in rows])
    res = {}
    for name in ("sunny", "snowy", "snowy_hidden"):
        m = cats == name
        if not m.any():
            continue
        sub = [r for r, k in zip(rows, m) if k]
        res[name] = {"raw": scores(predict(model, images[m]), coef[m], sub),
                     "desnowed": scores(predict(model, cleaned[m]), coef[m], sub)}
    return res
