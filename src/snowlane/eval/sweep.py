"""``snowlane sweep``: nRMSE and departures against friction, snow, test-time perturbation and dead time."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from snowlane.eval.protocol import EvalConfig, evaluate_policy
from snowlane.eval.table import ALL_POLICIES
from snowlane.plotting import pyplot

SWEEPS = {
    "friction": ("friction", [0.3, 0.5, 0.7, 0.9]),
    "snow": ("snow", ["none", "light", "heavy"]),
    "adversary": ("test_alpha", [0.0, 0.1, 0.2, 0.3]),
    "dead_time": ("dead_time_s", [0.0, 0.05, 0.1, 0.15]),
}


@dataclass(frozen=True)
class SweepConfig:
    """Arguments of ``snowlane sweep``."""

    sweeps: str = ",".join(SWEEPS)
    """Which sweeps: friction, snow, adversary, dead_time."""
    policies: str = ALL_POLICIES
    """Comma list of shipped names or checkpoint paths."""
    routes: int = 10
    """Routes per point (the same evaluation routes at every point)."""
    max_route_s: float = 60.0
    """Time limit per route (s)."""
    workers: int = 0
    """Parallel processes (0: one per core)."""
    out: str = "runs/sweep"
    """Output folder."""

    def validate(self) -> None:
        unknown = [s for s in self.sweeps.split(",") if s.strip() not in SWEEPS]
        if unknown:
            raise ValueError(f"unknown sweep(s) {unknown}: choose from {', '.join(SWEEPS)}")


def run_sweeps(cfg: SweepConfig) -> dict:
    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [p.strip() for p in cfg.policies.split(",") if p.strip()]
    base = EvalConfig(routes=cfg.routes, max_route_s=cfg.max_route_s, workers=cfg.workers)
    results: dict = {}
    for sweep in [s.strip() for s in cfg.sweeps.split(",")]:
        field, values = SWEEPS[sweep]
        results[sweep] = {}
        for name in names:
            rows = []
            for v in values:
                r = evaluate_policy(replace(base, policy=name, **{field: v}))
                rows.append({"value": v, "nrmse": r["nrmse"], "ci95": r["ci95"]["nrmse"],
                             "departures_per_km": r["departures_per_km"], "departures": r["departures"]})
            results[sweep][name] = rows
        _figure(sweep, field, results[sweep], out / f"sweep_{sweep}.png")
    (out / "sweep.json").write_text(json.dumps({"config": asdict(cfg), "results": results}, indent=1))
    return {"out": str(out), "figures": [str(out / f"sweep_{s}.png") for s in results]}


def _figure(sweep: str, field: str, rows: dict, path: Path) -> None:
    plt = pyplot()

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for name, pts in rows.items():
        xs = np.arange(len(pts)) if isinstance(pts[0]["value"], str) else [p["value"] for p in pts]
        y = [p["nrmse"] for p in pts]
        lo = [p["nrmse"] - p["ci95"][0] for p in pts]
        hi = [p["ci95"][1] - p["nrmse"] for p in pts]
        a1.errorbar(xs, y, yerr=[lo, hi], marker="o", capsize=3, label=name)
        a2.plot(xs, [p["departures_per_km"] for p in pts], marker="o", label=name)
    labels = {"friction": "tyre-road friction mu", "snow": "snow level", "test_alpha": "test-time perturbation alpha",
              "dead_time_s": "actuator dead time (s)"}
    for ax in (a1, a2):
        ax.set_xlabel(labels[field])
        if isinstance(next(iter(rows.values()))[0]["value"], str):
            ax.set_xticks(range(len(next(iter(rows.values())))), [p["value"] for p in next(iter(rows.values()))])
    a1.set_ylabel("nRMSE (95 % CI)")
    a2.set_ylabel("departures per km")
    a1.legend(fontsize=8)
    fig.suptitle(f"Robustness sweep: {sweep}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
