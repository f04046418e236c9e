"""``snowlane perception eval``: both networks on the held-out test split (town alder)."""

from __future__ import annotations

import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.perception.centerline import SHIPPED_WEIGHTS as CENTERLINE_WEIGHTS
from snowlane.perception.centerline import (
    category,
    desnow_all,
    evaluate_centerline,
    load_centerline,
    load_split,
    predict,
)
from snowlane.perception.desnow import SHIPPED_WEIGHTS as DESNOW_WEIGHTS
from snowlane.perception.desnow import evaluate, load_desnow, load_pairs
from snowlane.perception.figures import prediction_grid


def evaluate_perception(dataset: str, desnow_weights: str = "", centerline_weights: str = "",
                        figure: str = "") -> dict:
    desnow = load_desnow(desnow_weights or DESNOW_WEIGHTS)
    dcnn = load_centerline(centerline_weights or CENTERLINE_WEIGHTS)
    snowy, clean, _ = load_pairs(dataset, "test")
    res = {"split": "test (town alder)", "dataset": str(dataset),
           "desnow": evaluate(desnow, snowy, clean),
           "centerline": evaluate_centerline(dcnn, desnow, dataset, "test")}
    if figure:
        res["figure"] = str(sample_figure(dataset, desnow, dcnn, figure))
    return res


def sample_figure(dataset: str, desnow, dcnn, path: str, per_category: int = 4, seed: int = 0):
    """Test frames after desnowing, true (green) and predicted (magenta) centreline, 4 per category."""

    images, coef, rows = load_split(dataset, "test")
    rng = np.random.default_rng(seed)
    pick, captions = [], []
    for name in ("sunny", "snowy", "snowy_hidden"):
        idx = np.flatnonzero([category(r) == name for r in rows])
        for i in rng.choice(idx, size=min(per_category, len(idx)), replace=False) if len(idx) else []:
            pick.append(int(i))
            captions.append(name.replace("_", " "))
    cleaned = desnow_all(desnow, images[pick])
    preds = predict(dcnn, cleaned)
    cam = CameraConfig(width=images.shape[2], height=images.shape[1])
    return prediction_grid(list(cleaned), coef[pick], preds, cam, path, captions=captions)


def format_perception(res: dict) -> str:
    d = res["desnow"]
    lines = [f"test split: {res['split']}",
             f"desnowing on {d['images']} snowy frames: PSNR {d['psnr_snowy']:.2f} -> {d['psnr_desnowed']:.2f} dB, "
             f"SSIM {d['ssim_snowy']:.3f} -> {d['ssim_desnowed']:.3f}",
             "centreline DCNN (lateral offset error in cm at 0 / 0.5 / 1 m ahead: RMSE, median |e|; "
             "coefficient RMSE c0..c3):"]
    for cat, both in res["centerline"].items():
        for mode, s in both.items():
            off = " / ".join(f"{100 * v:.2f}" for v in s["offset_rmse_m"].values())
            med = " / ".join(f"{100 * v:.2f}" for v in s["offset_median_abs_m"].values())
            co = " ".join(f"{v:.3g}" for v in s["rmse"].values())
            lines.append(f"  {cat:<13}{mode:<9} n={s['frames']:<4} RMSE {off}  median {med} cm   coef {co}")
    if "figure" in res:
        lines.append(f"figure: {res['figure']}")
    return "\n".join(lines)
