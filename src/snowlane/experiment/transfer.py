"""``snowlane transfer experiment``: how much of the sim-to-real gap each way of fine-tuning closes, per minute of data.

For a reality (an emulated one: its truth scores the cells, and only here), a policy, minutes of data
``m`` and seeds ``s``, each cell:

1. records ``m`` minutes of the sim policy driving the reality (``snowlane record``, in-process, its own
   seeds: one recording of the most minutes per seed, cut to ``m`` for smaller cells);
2. identifies the twin from those minutes (``snowlane identify``), for the methods that need it;
3. fine-tunes (``snowlane fine-tune``: twin, hybrid, offline; and the baselines that learn from the real
   data alone: behaviour cloning of the recorded commands and the offline update, both from scratch);
4. scores the result on the reality's evaluation routes (``snowlane eval``: seeds 900 000 000 + k, never
   recorded or trained on), on the car's inputs.

Rows beside them: the zero-shot sim policy, its domain-randomised version (``<policy>-dr``, where one
is shipped), and the sim policy in the ``twin`` profile (the ideal). The gap closed by a cell is
``G = (E_zero-shot - E) / (E_zero-shot - E_twin)`` on the lateral RMSE and on departures per km (a
car that leaves the lane early has a small RMSE), with 95 % Student-t intervals over seeds. The ideal
row drives the twin with the twin's own perception; every other row uses the experiment's (adapted
perception, camera calibration, when given). Cells run in local processes (``workers``), or on a Ray cluster
(``--ray ADDRESS``; ``pip install snowlane[cluster]``).

Files in ``out``: ``data/<policy>-s<seed>/`` (recordings), ``cells/<policy>-<row>[-m<m>-s<seed>]/`` (identification,
fine-tuned policy, its report, and ``result.json``: a rerun of the same command, or of a grid extended by minutes,
seeds or methods, reads the cells it already has), ``experiment.json`` and ``gap_closed.png``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snowlane.agents.common import file_hash
from snowlane.agents.registry import checkpoint_path, policy_hash
from snowlane.eval.protocol import EvalConfig
from snowlane.experiment.car_eval import evaluate
from snowlane.hil.car import CarNodeConfig
from snowlane.hil.record import RecordConfig, record
from snowlane.plotting import pyplot
from snowlane.sim.reality import load_profile
from snowlane.transfer.dataset import recordings
from snowlane.transfer.finetune import METHODS, FineTuneConfig, fine_tune
from snowlane.transfer.identify import IdentifyConfig, run_identify

BASELINES = ("bc-scratch", "offline-scratch")
"""Rows that learn from the recorded data alone, from fresh networks."""


@dataclass(frozen=True)
class ExperimentConfig:
    """Arguments of ``snowlane transfer experiment``."""

    reality: str = "jetracer-tatami"
    """The reality (a name, 'random:<seed>' or a profile file); its truth scores the cells."""
    policy: str = "ar-rdpg"
    """Policies, comma-separated (shipped names or checkpoints)."""
    method: str = "hybrid,offline,twin"
    """Fine-tuning methods, comma-separated (twin, hybrid, offline)."""
    baselines: bool = True
    """Also the from-scratch rows (behaviour cloning, offline update) on the same data."""
    minutes: str = "1,2,5"
    """Minutes of recorded driving per cell, comma-separated."""
    seeds: int = 3
    """Seeds per cell (recording, identification split and training)."""
    out: str = "runs/transfer-experiment"
    routes: int = 10
    """Evaluation routes per score."""
    max_route_s: float = 30.0
    """Longest evaluation route (s)."""
    steps: int = FineTuneConfig.steps
    """Fine-tuning env steps (twin, hybrid) or updates (offline and the baselines); the rest of each fine-tuning is
    'snowlane fine-tune''s defaults (its scoring on held-out routes and the policy it keeps included)."""
    inputs: str = "perceived+map"
    """What the policies read in the scoring: the car's inputs ('perceived+map', in the env) or 'car' (each route
    driven by the car's own stack, as ``snowlane eval --inputs car``)."""
    fine_tune_inputs: str = FineTuneConfig.inputs
    """What the policy reads while fine-tuning in the calibrated twin ('snowlane fine-tune --inputs'): 'perceived'
    (the car's pipeline on the twin's frames), 'truth' (fast) or 'modelled'."""
    keep_by: str = FineTuneConfig.keep_by
    """How each fine-tuning ranks its scored policies ('snowlane fine-tune --keep-by': 'reward' or 'lateral')."""
    driver: str = "policy"
    """Who drives the recorded minutes: 'policy' (the sim policy itself) or 'manual' (a person with a gamepad; here the
    emulated driver). Recordings before session 32's fix of the twin's T265 latency left the lane every few metres
    after their first route, and the twin identified from them was wrong (dead time +20 ms, no drive fit); since,
    5 minutes of AR-RDPG driving tatami (with --excite) give 10-11 drives and a dead time of 79-87 ms for 80
    (docs/transfer.md)."""
    excite: bool = True
    """Superimpose the identification signal on the recorded drives (record --excite: the dead time and lags need
    its steps)."""
    centerline_weights: str = ""
    """Adapted centreline weights for every row (recording, fine-tuning, scoring); empty: the shipped ones."""
    camera_calibration: str = ""
    """The reality's camera calibration for every row; empty: frames as they come."""
    workers: int = 1
    """Cells run in this many local processes."""
    ray: str = ""
    """Run the cells on this Ray cluster ('auto', 'ray://host:10001'; 'local' starts one here)."""
    progress: bool = True

    def lists(self) -> tuple[list[str], list[str], list[float]]:
        policies = [p.strip() for p in self.policy.split(",") if p.strip()]
        methods = [m.strip() for m in self.method.split(",") if m.strip()]
        try:
            minutes = [float(m) for m in self.minutes.split(",") if m.strip()]
        except ValueError:
            raise ValueError(f"minutes must be comma-separated numbers, got {self.minutes!r}") from None
        return policies, methods, minutes

    def validate(self) -> None:
        policies, methods, minutes = self.lists()
        if not policies or not minutes:
            raise ValueError("give at least one policy and one number of minutes")
        bad = [m for m in methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method(s) {bad}: choose from {', '.join(METHODS)}")
        if any(not 0 < m <= 60 for m in minutes):
            raise ValueError(f"minutes must be in (0, 60], got {minutes}")
        if not 1 <= self.seeds <= 20 or self.routes < 1 or self.workers < 1 or self.steps < 1:
            raise ValueError("seeds must be in [1, 20]; routes, workers and steps >= 1")
        from snowlane.transfer.finetune import INPUTS, KEEP_BY

        if self.keep_by not in KEEP_BY:
            raise ValueError(f"keep_by must be one of {', '.join(KEEP_BY)}, got {self.keep_by!r}")
        if self.driver not in ("policy", "manual"):
            raise ValueError(f"driver must be 'policy' or 'manual', got {self.driver!r}")

        if self.inputs not in SCORED_INPUTS:
            raise ValueError(f"inputs must be one of {', '.join(SCORED_INPUTS)}, got {self.inputs!r}")
        if self.fine_tune_inputs not in INPUTS:
            raise ValueError(f"fine_tune_inputs must be one of {', '.join(INPUTS)}, got {self.fine_tune_inputs!r}")
        load_profile(self.reality)
        for p in policies:
            if not checkpoint_path(p).exists():
                raise ValueError(f"policy {p!r}: no such shipped policy or checkpoint")


SCORED_INPUTS = ("perceived+map", "car", "perceived", "truth")
"""What the scoring may feed the policies (``snowlane eval --inputs``; 'modelled' needs a model of the reality)."""


# ---------------------------------------------------------------------------- cells
CAR_DESNOWS = CarNodeConfig.desnow
"""Whether the car's pipeline desnows (its default: no): every recording and score of the experiment runs it."""

def _score(cfg: ExperimentConfig, policy: str, reality: str, adapted: bool = True) -> dict:
    """Evaluation routes of ``reality``; ``adapted``: with the experiment's perception (else the twin's own). The car's
    pipeline, as recorded and fine-tuned: no desnowing (and 'fine-tune perception' adapts the DCNN on raw frames)."""
    ecfg = EvalConfig(policy=policy, routes=cfg.routes, reality=reality, inputs=cfg.inputs,
                      max_route_s=cfg.max_route_s, workers=1, desnow=CAR_DESNOWS,
                      centerline_weights=cfg.centerline_weights if adapted else "",
                      camera_calibration=cfg.camera_calibration if adapted else "")
    r = evaluate(ecfg)
    return {k: r[k] for k in ("rmse_m", "departures", "departures_per_km", "completion", "distance_km", "mean_speed_mps")} | \
        {"rmse_ci95": r["ci95"]["rmse_m"]}


GRID_FIELDS = ("policy", "method", "baselines", "minutes", "seeds", "out", "workers", "ray", "progress")
"""Config fields that say which cells to run, not what one cell computes: a cell's stored result survives them."""


BEFORE = {"keep_by": "reward"}
"""Settings added since cells were first stored, and the value the code had before each (a stored cell without the
field was computed with it)."""


def _fingerprint(cell: dict) -> dict:
    """What a cell's result depends on: its own row, policy, minutes, seed and data, and every config field that is
    not one of ``GRID_FIELDS``. A field that a stored fingerprint lacks (a setting added since) reads as what the code
    computed before it existed (``BEFORE``), else as its default."""
    defaults = {k: v for k, v in dataclasses.asdict(ExperimentConfig()).items() if k not in GRID_FIELDS} | BEFORE
    return json.loads(json.dumps({**{k: v for k, v in cell.items() if k != "config"},
                                  "config": {**defaults, **{k: v for k, v in cell["config"].items()
                                                            if k not in GRID_FIELDS}}}, default=float))


def cell_folder(cell: dict) -> Path:
    name = cell["row"] if cell["seed"] < 0 else f"{cell['row']}-m{cell['minutes']:g}-s{cell['seed']}"
    return Path(cell["config"]["out"]) / "cells" / f"{Path(cell['policy']).stem}-{name}".replace(" ", "-")


def run_cell(cell: dict) -> dict:
    """One cell (a plain dict in and out: it travels to worker processes and Ray tasks). A cell whose
    ``result.json`` in its folder was computed from the same fingerprint is read back, not recomputed: an interrupted
    grid resumes, and a grid extended by minutes, seeds or methods runs only its new cells."""
    folder = cell_folder(cell)
    stored = folder / "result.json"
    if stored.exists():
        try:
            got = json.loads(stored.read_text())
        except (OSError, ValueError):
            got = {}
        if isinstance(got, dict) and isinstance(got.get("fingerprint"), dict) and \
                _fingerprint(got["fingerprint"]) == _fingerprint(cell):
            return {**cell, **got["result"], "cached": True}
    result = _compute_cell(cell, folder)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = stored.with_suffix(".tmp")
    tmp.write_text(json.dumps({"fingerprint": _fingerprint(cell), "result": result}, indent=1, default=float))
    tmp.replace(stored)
    return {**cell, **result}


def _compute_cell(cell: dict, folder: Path) -> dict:
    cfg = ExperimentConfig(**cell["config"])
    t0 = time.time()
    row, policy = cell["row"], cell["policy"]
    if row in ("zero-shot", "domain-randomised"):
        return {**_score(cfg, cell["checkpoint"], cfg.reality), "wall_s": round(time.time() - t0, 1)}
    if row == "twin (ideal)":
        # the ideal: the sim policy where it was trained, with the perception trained there
        return {**_score(cfg, cell["checkpoint"], "twin", adapted=False), "wall_s": round(time.time() - t0, 1)}
    folder.mkdir(parents=True, exist_ok=True)
    data = cell["data"]
    method = "offline" if row in BASELINES else row
    calibrated = ""
    if method != "offline":
        calibrated = str(folder / "calibrated.json")
        run_identify(data, IdentifyConfig(out=calibrated, minutes=cell["minutes"]), None)
    ft = fine_tune(data, FineTuneConfig(
        policy=policy, out=str(folder), method=method, minutes_cap=cell["minutes"], calibrated=calibrated,
        centerline_weights=cfg.centerline_weights, camera_calibration=cfg.camera_calibration, desnow=CAR_DESNOWS,
        steps=cfg.steps,
        eval_every=min(FineTuneConfig.eval_every, cfg.steps), seed=cell["seed"], progress=False,
        inputs=cfg.fine_tune_inputs, from_scratch=row in BASELINES, bc_alpha=0.0 if row == "bc-scratch" else -1.0,
        critic_warmup=0 if row == "bc-scratch" else min(FineTuneConfig.critic_warmup, cfg.steps // 3),
        keep_by=cfg.keep_by))
    return {**_score(cfg, ft["out"], cfg.reality), "fine_tune_wall_s": ft["wall_s"], "wall_s": round(time.time() - t0, 1)}


def _data_hash(folder: str) -> str:
    """sha256 prefix of a data folder's recordings (names and contents, in order; never its truth files)."""
    h = hashlib.sha256()
    for f in recordings(folder):
        h.update(f.relative_to(folder).as_posix().encode() + b"\0" + file_hash(f).encode())
    return h.hexdigest()[:16]


def _cells(cfg: ExperimentConfig, data: dict) -> list[dict]:
    """Every cell of the grid. Each names the files it reads by content (``files``: sha256 prefixes of the
    checkpoint, the perception files and the recordings), so a file replaced under the same name is a new cell."""
    policies, methods, minutes = cfg.lists()
    conf = dataclasses.asdict(cfg)
    perception = {k: file_hash(conf[k]) for k in ("centerline_weights", "camera_calibration") if conf[k]}
    data_hash = {key: _data_hash(folder) for key, folder in data.items()}
    out = []
    for p in policies:
        base = {"config": conf, "policy": p, "minutes": 0.0, "seed": -1}
        mine = {"policy": policy_hash(p), **perception}
        out.append({**base, "row": "zero-shot", "checkpoint": p, "files": mine})
        out.append({**base, "row": "twin (ideal)", "checkpoint": p, "files": {"policy": mine["policy"]}})
        dr = f"{p}-dr"
        if checkpoint_path(dr).exists():
            out.append({**base, "row": "domain-randomised", "checkpoint": dr, "files": {**perception, "policy": policy_hash(dr)}})
        for row in [*methods, *(BASELINES if cfg.baselines else ())]:
            for m in minutes:
                for s in range(cfg.seeds):
                    out.append({**base, "row": row, "minutes": m, "seed": s, "data": data[(p, s)],
                                "files": {**mine, "data": data_hash[(p, s)]}})
    return out


def _record(cfg: ExperimentConfig, policy: str, seed: int, minutes: float) -> str:
    manual = cfg.driver == "manual"
    folder = Path(cfg.out) / "data" / (f"manual-s{seed}" if manual else f"{Path(policy).stem}-s{seed}")
    marker = folder / "recorded_by.json"
    by = {"policy": policy, "policy_sha256": "" if manual else policy_hash(policy), "reality": cfg.reality,
          "minutes": minutes, "excite": cfg.excite}
    if (folder / "session-000" / "session.mcap").exists():
        try:
            was = json.loads(marker.read_text()) if marker.exists() else None
        except (OSError, ValueError):
            was = {}
        if was is None:  # a folder from before the marker existed is taken as it is
            return str(folder)
        differ = sorted(k for k in by if k != "minutes" and was.get(k) != by[k])
        if differ or not isinstance(was.get("minutes"), (int, float)) or was["minutes"] < minutes:
            what = ", ".join(f"{k} {was.get(k)!r} (this grid: {by[k]!r})" for k in differ) or \
                f"{was.get('minutes')} minutes of driving (this grid needs {minutes:g})"
            raise ValueError(f"{folder} was recorded with {what}: give the grid another --out or move that folder away")
        return str(folder)
    record(RecordConfig(reality=cfg.reality, policy=policy, manual=manual, minutes=minutes, out=str(folder), seed=seed,
                        desnow=CAR_DESNOWS, camera_calibration=cfg.camera_calibration,
                        centerline_weights=cfg.centerline_weights, excite=cfg.excite, rrd=False, progress=False))
    folder.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(by))
    return str(folder)


def _map(cfg: ExperimentConfig, cells: list[dict], say) -> list[dict]:
    if cfg.ray:
        try:
            import ray
        except ImportError:
            raise ValueError("--ray needs Ray: pip install 'snowlane[cluster]'") from None
        ray.init(address=None if cfg.ray == "local" else cfg.ray, ignore_reinit_error=True, log_to_driver=False)
        task = ray.remote(run_cell)
        return ray.get([task.remote(c) for c in cells])
    if cfg.workers == 1:
        res = []
        for k, c in enumerate(cells):
            res.append(run_cell(c))
            say(f"  cell {k + 1}/{len(cells)}: {c['row']} m={c['minutes']:g} seed {c['seed']}: "
                f"RMSE {res[-1]['rmse_m']:.4f} m ({res[-1]['wall_s']:.0f} s{', stored' if res[-1].get('cached') else ''})")
        return res
    with ProcessPoolExecutor(cfg.workers) as pool:
        return list(pool.map(run_cell, cells))


# ---------------------------------------------------------------------------- the table
def t_interval(values: list[float]) -> list[float]:
    """Mean and 95 % Student-t interval over seeds ([mean, mean] for one seed)."""
    from scipy import stats

    v = np.asarray(values, float)
    m = float(v.mean())
    if len(v) < 2:
        return [m, m]
    h = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return [m - h, m + h]


def _closed(zero: float, ideal: float, values: list[float]) -> list[float]:
    """G of each value: the share of the zero-shot policy's gap to the ideal that it closes (NaN without a gap)."""
    gap = zero - ideal
    return [(zero - x) / gap if gap > 0 else float("nan") for x in values]


def summarise(results: list[dict]) -> list[dict]:
    """One row per (policy, row, minutes): lateral RMSE, departures/km and the gap closed on each, with intervals
    (G is NaN where the zero-shot policy is no worse than the ideal)."""
    rows = []
    for p in dict.fromkeys(r["policy"] for r in results):
        mine = [r for r in results if r["policy"] == p]
        zero = next(r for r in mine if r["row"] == "zero-shot")
        ideal = next(r for r in mine if r["row"] == "twin (ideal)")

        keys = dict.fromkeys((r["row"], r["minutes"]) for r in mine)
        for row, m in keys:
            cell = [r for r in mine if r["row"] == row and r["minutes"] == m]
            e = [r["rmse_m"] for r in cell]
            g = _closed(zero["rmse_m"], ideal["rmse_m"], e)
            gd = _closed(zero["departures_per_km"], ideal["departures_per_km"], [r["departures_per_km"] for r in cell])
            rows.append({"policy": p, "row": row, "minutes": m, "seeds": len(cell),
                         "rmse_m": float(np.mean(e)), "rmse_ci95": t_interval(e) if len(cell) > 1 else cell[0]["rmse_ci95"],
                         "departures_per_km": float(np.mean([r["departures_per_km"] for r in cell])),
                         "completion": float(np.mean([r["completion"] for r in cell])),
                         "gap_closed": float(np.mean(g)), "gap_closed_ci95": t_interval(g),
                         "gap_closed_departures": float(np.mean(gd)), "gap_closed_departures_ci95": t_interval(gd),
                         "wall_s_per_cell": float(np.mean([r["wall_s"] for r in cell]))})
    return rows


def run_experiment(cfg: ExperimentConfig, progress=None) -> dict:
    cfg.validate()
    say = progress or (lambda msg: None)
    t0 = time.time()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    policies, _, minutes = cfg.lists()
    data = {}
    for p in policies:
        for s in range(cfg.seeds):
            say(f"recording {max(minutes):g} min of {p} in {cfg.reality} (seed {s})")
            data[(p, s)] = _record(cfg, p, s, max(minutes))
    cells = _cells(cfg, data)
    say(f"{len(cells)} cells")
    results = _map(cfg, cells, say)
    rows = summarise(results)
    figure = _figure(out / "gap_closed.png", rows)
    res = {"reality": cfg.reality, "rows": rows, "cells": [{k: v for k, v in r.items() if k != "config"} for r in results],
           "figure": figure, "wall_s": round(time.time() - t0, 1), "config": dataclasses.asdict(cfg)}
    (out / "experiment.json").write_text(json.dumps(res, indent=1, default=float))
    return res


def stored_table(folder: str, policy: str = "") -> dict:
    """The table and figure of every cell stored under ``folder``/cells (``snowlane transfer table``): grids run one
    after another into one folder (more minutes for one method, baselines at one size) read as one experiment.
    ``policy``: only that policy's rows (comma-separated names; empty: all). Cells of one policy that disagree on a
    setting (another reality, scoring or step count) are refused, naming it: their rows would not compare."""
    root = Path(folder)
    files = sorted((root / "cells").glob("*/result.json"))
    if not files:
        raise ValueError(f"{folder}: no stored cells (cells/*/result.json); run 'snowlane transfer experiment --out {folder}'")
    wanted = {q.strip() for q in policy.split(",") if q.strip()}
    results, settings = [], {}
    for f in files:
        try:
            got = json.loads(f.read_text())
            cell, result = _fingerprint(got["fingerprint"]), got["result"]
            conf = cell["config"]
            row = {k: cell[k] for k in ("policy", "row", "minutes", "seed")}
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{f}: not a stored cell ({type(e).__name__}: {e})") from None
        if wanted and cell["policy"] not in wanted:
            continue
        first = settings.setdefault(cell["policy"], (f, conf))
        differ = sorted(k for k in set(conf) | set(first[1]) if conf.get(k) != first[1].get(k))
        if differ:
            raise ValueError(f"{f} and {first[0]} were computed with different {', '.join(differ)}: "
                             f"put grids that differ there in folders of their own")
        results.append({**row, **result})
    for p in dict.fromkeys(r["policy"] for r in results):
        missing = {"zero-shot", "twin (ideal)"} - {r["row"] for r in results if r["policy"] == p}
        if missing:
            raise ValueError(f"{folder}: {p} has no stored {' or '.join(sorted(missing))} row, which G needs")
    if not results:
        raise ValueError(f"{folder}: no stored cells of {policy}")
    order = ["zero-shot", "twin (ideal)", "domain-randomised", *METHODS, *BASELINES]
    results.sort(key=lambda r: (r["policy"], order.index(r["row"]) if r["row"] in order else len(order), r["row"],
                                r["minutes"], r["seed"]))
    rows = summarise(results)
    conf = next(iter(settings.values()))[1]
    cell_s = float(sum(r["wall_s"] for r in results))
    return {"reality": conf["reality"], "rows": rows, "cells": results, "figure": _figure(root / "gap_closed.png", rows),
            "cell_s": cell_s, "title": f"{len(results)} stored cells in {conf['reality']} ({cell_s:.0f} s of cell time)",
            "settings": {p: c for p, (_, c) in settings.items()}}


def _figure(path: Path, rows: list[dict]) -> str:
    """G against minutes of data, one line per method: on the lateral RMSE and on departures per km (a car that
    leaves the lane early has a small RMSE, so both are shown)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    minutes = sorted({r["minutes"] for r in rows if r["minutes"] > 0}) or [1.0]
    for ax, key, title in ((axes[0], "gap_closed", "on lateral RMSE"),
                           (axes[1], "gap_closed_departures", "on departures per km")):
        if not any(np.isfinite(r[key]) for r in rows if r["minutes"] > 0):
            ax.text(0.5, 0.5, "undefined: the zero-shot policy is\nno worse than the ideal here", ha="center",
                    va="center", transform=ax.transAxes, fontsize=9)
        colour = {}  # a policy's domain-randomised line in the colour of its first method's
        for (p, row) in dict.fromkeys((r["policy"], r["row"]) for r in rows if r["minutes"] > 0):
            pts = sorted((r["minutes"], r[key], *r[f"{key}_ci95"]) for r in rows if r["policy"] == p and r["row"] == row)
            m, g, lo, hi = (np.array(v, float) for v in zip(*pts))
            bars = ax.errorbar(m, g, yerr=[np.nan_to_num(g - lo), np.nan_to_num(hi - g)], marker="o", capsize=3,
                               label=f"{p} {row}")
            colour.setdefault(p, bars[0].get_color())
        for r in rows:
            if r["row"] == "domain-randomised" and np.isfinite(r[key]):
                ax.axhline(r[key], ls="--", lw=1, color=colour.get(r["policy"], "grey"),
                           label=f"{r['policy']} domain-randomised")
        ax.axhline(0, color="k", lw=0.6)
        ax.axhline(1, color="k", lw=0.6, ls=":")
        ax.set_xlim(0, max(minutes) * 1.1 + 0.2)
        ax.set_xlabel("minutes of recorded driving")
        ax.set_ylabel("gap closed G")
        ax.set_title(f"G {title} (95 % CI over seeds)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _g(g: float, lo: float, hi: float) -> str:
    """A gap closed with its interval; 'undefined' where the zero-shot policy is no worse than the ideal."""
    return f"{g:.2f} [{lo:.2f}, {hi:.2f}]" if math.isfinite(g) else "undefined (no gap)"


def format_experiment(r: dict) -> str:
    lines = [r.get("title") or f"transfer experiment in {r['reality']} ({r['wall_s']:.0f} s)",
             "| policy | row | minutes | seeds | lateral RMSE (m) [95 % CI] | departures/km | route completion | "
             "G on RMSE [95 % CI] | G on departures/km [95 % CI] | wall s/cell |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for x in r["rows"]:
        lo, hi = x["rmse_ci95"]
        glo, ghi = x["gap_closed_ci95"]
        dlo, dhi = x["gap_closed_departures_ci95"]
        lines.append(f"| {x['policy']} | {x['row']} | {x['minutes']:g} | {x['seeds']} | {x['rmse_m']:.4f} [{lo:.4f}, {hi:.4f}] | "
                     f"{x['departures_per_km']:.1f} | {x['completion']:.2f} | {_g(x['gap_closed'], glo, ghi)} | "
                     f"{_g(x['gap_closed_departures'], dlo, dhi)} | {x['wall_s_per_cell']:.0f} |")
    lines.append(f"figure: {r['figure']}")
    return "\n".join(lines)
