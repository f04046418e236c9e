"""Figures of the perception training runs: loss curves and sample predictions drawn on images."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from snowlane.contract.camera import cubic_pixels
from snowlane.plotting import pyplot


class RunLog:
    """The shared bookkeeping of a perception training run: progress bar, loss curve, outputs."""

    def __init__(self, out: Path, total: int, desc: str, progress: bool):
        self.out, self.curve, self.bar = out, [], None
        if progress:

            self.bar = tqdm(total=total, desc=desc, unit="step")

    def row(self, row: dict) -> None:
        self.curve.append(row)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{row['loss']:.4f}", refresh=False)

    def finish(self, cfg, title: str, val_key: str) -> None:
        """Close the bar; write config.json, curve.json and loss.png next to the weights."""

        if self.bar is not None:
            self.bar.close()
        (self.out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
        (self.out / "curve.json").write_text(json.dumps(self.curve))
        loss_figure(self.curve, self.out / "loss.png", title, val_key)


def loss_figure(curve: list[dict], path: str | Path, title: str, val_key: str) -> Path:
    """Training loss (raw and a 50-step running mean) and the validation score, one figure."""
    plt = pyplot()

    steps = np.array([r["step"] for r in curve])
    loss = np.array([r["loss"] for r in curve])
    k = min(50, len(loss))
    smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(steps, loss, color="0.8", lw=0.6, label="training loss (per step)")
    ax.plot(steps[k - 1:], smooth, color="C0", label=f"training loss ({k}-step mean)")
    ax.set_yscale("log")
    ax.set_xlabel("gradient step")
    ax.set_ylabel("loss")
    val = [(r["step"], r[val_key]) for r in curve if val_key in r]
    if val:
        ax2 = ax.twinx()
        ax2.plot(*zip(*val), "o-", color="C3", label=val_key.replace("_", " "))
        ax2.set_ylabel(val_key.replace("_", " "), color="C3")
        h2, l2 = ax2.get_legend_handles_labels()
    else:
        h2, l2 = [], []
    h1, l1 = ax.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper right")
    ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def draw_centerline(image: np.ndarray, coef, camera, color, thickness: int = 1) -> np.ndarray:
    """Draw the vehicle-frame cubic ``coef`` (4,) onto ``image`` seen by ``camera`` (in place)."""

    px = cubic_pixels(camera, coef, samples=40)
    if len(px) >= 2:
        cv2.polylines(image, [np.round(px * 4).astype(np.int32)], False, color, thickness, cv2.LINE_AA, shift=2)
    return image


def prediction_grid(images: list[np.ndarray], truths, preds, camera, path: str | Path, scale: int = 3,
                    captions: list[str] | None = None) -> Path:
    """Images with the true (green) and predicted (magenta) centreline, tiled in rows of 4."""
    tiles = []
    for k, (im, t, p) in enumerate(zip(images, truths, preds)):
        big = cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        cam = dataclasses.replace(camera, width=big.shape[1], height=big.shape[0])
        draw_centerline(big, t, cam, (40, 220, 40), thickness=2)
        draw_centerline(big, p, cam, (230, 40, 230), thickness=2)
        if captions:
            cv2.putText(big, captions[k], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1, cv2.LINE_AA)
        tiles.append(big)
    while len(tiles) % 4:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.vstack([np.hstack(tiles[r:r + 4]) for r in range(0, len(tiles), 4)])
    path = Path(path)
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    return path


def desnow_grid(snowy: np.ndarray, desnowed: np.ndarray, clean: np.ndarray, path: str | Path, scale: int = 2) -> Path:
    """One row per sample: snowy input | desnowed output | clean target."""
    rows = [np.hstack([cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
                       for im in (a, b, c)]) for a, b, c in zip(snowy, desnowed, clean)]
    grid = np.vstack(rows)
    for k, label in enumerate(("snowy input", "desnowed", "clean target")):
        cv2.putText(grid, label, (k * snowy.shape[2] * scale + 4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1,
                    cv2.LINE_AA)
    path = Path(path)
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    return path
