"""The training figure: episodic return vs environment steps with a moving average, runs overlaid."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from snowlane.plotting import pyplot


def read_metrics(run: Path) -> dict:
    rows = list(csv.DictReader(open(Path(run) / "metrics.csv")))
    train = [r for r in rows if r["kind"] == "train"]
    ev = [r for r in rows if r["kind"] == "eval"]
    algo = Path(run).name
    cfg = Path(run) / "config.json"
    if cfg.exists():
        algo = json.loads(cfg.read_text())["train"]["algo"]
    f = lambda rs, k: np.array([float(r[k]) for r in rs])  # noqa: E731
    return {"algo": algo, "step": f(train, "step"), "return": f(train, "return"),
            "eval_step": f(ev, "step"), "eval_return": f(ev, "return"), "eval_rmse": f(ev, "rmse_m")}


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if len(x) == 0:
        return x
    window = max(1, min(window, len(x)))
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = (c[window:] - c[:-window]) / window
    return np.concatenate([np.cumsum(x[: window - 1]) / np.arange(1, window), out])


def plot_training(runs: list[Path], out: Path, window: int = 20) -> Path:
    plt = pyplot()

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    for run in runs:
        m = read_metrics(run)
        line, = ax.plot(m["step"], moving_average(m["return"], window), lw=2, label=m["algo"])
        ax.plot(m["step"], m["return"], lw=0.5, alpha=0.3, color=line.get_color())
        if len(m["eval_step"]):
            ax2.plot(m["eval_step"], m["eval_rmse"] * 100, "o-", color=line.get_color(), label=m["algo"])
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return")
    ax.set_title(f"training return (thin: episodes, thick: moving average of {window})")
    ax.legend()
    ax2.set_xlabel("environment steps")
    ax2.set_ylabel("held-out lateral RMSE (cm)")
    ax2.set_title("evaluation (no adversary, no noise)")
    ax2.legend()
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
