"""``snowlane table``: Table II for all controllers, with the paper's figures, in one folder."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from snowlane.agents.curves import plot_training
from snowlane.agents.registry import CLASSICAL, make_policy, shipped_policy_path
from snowlane.eval.protocol import EvalConfig, evaluate_policy
from snowlane.eval.rollout import run_episode
from snowlane.plotting import pyplot
from snowlane.seeds import EVALUATION_SEED_BASE
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.town import TOWN_NAMES

PAPER_TABLE_II = {  # RMSE (m), nRMSE, sigma (m); CARLA, 3.5 m lanes, mu = 0.5
    "ddpg": (0.42, 0.120, 0.22), "ar-ddpg": (0.34, 0.097, 0.17),
    "ar-rdpg": (0.27, 0.077, 0.14), "ar-cadpg": (0.23, 0.066, 0.11)}
ALL_POLICIES = "ddpg,ar-ddpg,ar-rdpg,ar-cadpg,stanley,pure-pursuit"


@dataclass(frozen=True)
class TableConfig:
    """Arguments of ``snowlane table``."""

    policies: str = ALL_POLICIES
    """Comma list of shipped names or checkpoint paths."""
    routes: int = 50
    """Routes per policy (paper: 50)."""
    friction: float = 0.5
    """Tyre-road friction (paper validation: 0.5)."""
    snow: str = "heavy"
    """Snow level."""
    command_route: int = 17
    """Route index (of the evaluation set) for the command and path figures."""
    max_route_s: float = 90.0
    """Time limit per route (s)."""
    workers: int = 0
    """Parallel processes (0: one per core)."""
    out: str = "runs/table"
    """Output folder."""


def make_table(cfg: TableConfig) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [p.strip() for p in cfg.policies.split(",") if p.strip()]
    results = {}
    for name in names:
        ecfg = EvalConfig(policy=name, routes=cfg.routes, friction=cfg.friction, snow=cfg.snow,
                          max_route_s=cfg.max_route_s, workers=cfg.workers)
        results[name] = evaluate_policy(ecfg)
    traces = {name: _trace(name, cfg) for name in names}
    (out / "table.json").write_text(json.dumps({"config": asdict(cfg), "results": results}, indent=1))
    md = markdown(results, cfg)
    (out / "table.md").write_text(md)
    _figure_table(results, out / "table.png")
    _figure_commands(traces, out / "commands.png", cfg)
    _figure_paths(traces, out / "paths.png", cfg)
    curves = _figure_training(names, out / "training.png")
    return {"out": str(out), "markdown": md, "figures": [str(out / f) for f in
                                                         ("table.png", "commands.png", "paths.png")] + curves}


def markdown(results: dict, cfg: TableConfig) -> str:
    first = EVALUATION_SEED_BASE
    lines = [f"Table II on the twin: {cfg.routes} routes over the four towns, mu = {cfg.friction}, "
             f"snow {cfg.snow}, 2 hidden markers per route, evaluation seeds {first}..{first + cfg.routes - 1}; "
             "mean [95 % bootstrap CI] over routes.", "",
             "| controller | RMSE (m) | nRMSE | sigma (m) | departures / km | stalls / km | completion | paper nRMSE |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in results.items():
        ci = r["ci95"]
        paper = f"{PAPER_TABLE_II[name][1]:.3f}" if name in PAPER_TABLE_II else "—"
        lines.append(f"| {name} | {r['rmse_m']:.4f} [{ci['rmse_m'][0]:.4f}, {ci['rmse_m'][1]:.4f}] "
                     f"| {r['nrmse']:.3f} [{ci['nrmse'][0]:.3f}, {ci['nrmse'][1]:.3f}] "
                     f"| {r['std_m']:.4f} | {r['departures_per_km']:.2f} ({r['departures']}) "
                     f"| {r['stalls_per_km']:.2f} ({r['stalls']}) "
                     f"| {r['completion']:.3f} | {paper} |")
    rl = [n for n in ("ddpg", "ar-ddpg", "ar-rdpg", "ar-cadpg") if n in results]
    if len(rl) == 4:
        order = sorted(rl, key=lambda n: -results[n]["rmse_m"])
        same = order == ["ddpg", "ar-ddpg", "ar-rdpg", "ar-cadpg"]
        lines += ["", f"RMSE order here, worst to best: {' > '.join(order)}; the paper's: "
                      f"ddpg > ar-ddpg > ar-rdpg > ar-cadpg ({'reproduced' if same else 'not reproduced'})."]
    return "\n".join(lines) + "\n"


def _trace(name: str, cfg: TableConfig) -> dict:

    policy = make_policy(name)
    size = getattr(policy, "image_size", 64)
    k = cfg.command_route
    env = LaneKeepingEnv(observation=policy.observation, town=TOWN_NAMES[k % 4], friction=cfg.friction, snow=cfg.snow,
                         hidden_markers=2, width=size, height=size, max_episode_s=cfg.max_route_s)
    log = run_episode(env, policy, seed=EVALUATION_SEED_BASE + k)
    trace = {"x": log.x, "y": log.y, "steering": log.steering, "throttle": log.throttle, "event": log.event,
             "route": env.route.path.points()[::20], "texture": env.road_texture(), "frame": env.texture_frame,
             "dt": env.config.physics.control_dt_s}
    env.close()
    return trace


def _plt():
    return pyplot()


def _figure_table(results: dict, path: Path) -> None:
    plt = _plt()
    names = list(results)
    fig, ax = plt.subplots(figsize=(8, 4))
    x = np.arange(len(names))
    ours = [results[n]["nrmse"] for n in names]
    err = np.array([[results[n]["nrmse"] - results[n]["ci95"]["nrmse"][0],
                     results[n]["ci95"]["nrmse"][1] - results[n]["nrmse"]] for n in names]).T
    ax.bar(x - 0.2, ours, 0.4, yerr=err, capsize=4, label="snowlane twin (95 % CI)")
    paper = [PAPER_TABLE_II.get(n, (0, np.nan, 0))[1] for n in names]
    ax.bar(x + 0.2, paper, 0.4, label="paper, CARLA (Table II)")
    ax.set_xticks(x, names)
    ax.set_ylabel("nRMSE = RMSE / lane width")
    ax.set_title("Lane-tracking error, 50 routes, mu = 0.5, heavy snow")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _figure_commands(traces: dict, path: Path, cfg: TableConfig) -> None:
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    for name in [n for n in ("ar-rdpg", "ar-cadpg") if n in traces] or list(traces)[:2]:
        t = traces[name]
        time = np.arange(len(t["steering"])) * t["dt"]
        axes[0].plot(time, t["steering"], label=name)
        axes[1].plot(time, t["throttle"], label=name)
    axes[0].set_ylabel("steering [-1, 1]")
    axes[1].set_ylabel("throttle [-1, 1]")
    axes[1].set_xlabel("time (s)")
    axes[0].set_title(f"Commands on evaluation route {cfg.command_route}")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _figure_paths(traces: dict, path: Path, cfg: TableConfig) -> None:
    plt = _plt()
    any_t = next(iter(traces.values()))
    tex, frame = any_t["texture"], any_t["frame"]
    rows, cols = tex.shape[:2]
    extent = (frame.xmin, frame.xmin + cols * frame.texel_m, frame.ymax - rows * frame.texel_m, frame.ymax)
    fig, ax = plt.subplots(figsize=(8, 8))
    ax.imshow(tex[::4, ::4], extent=extent)
    r = np.asarray(any_t["route"])
    ax.plot(r[:, 0], r[:, 1], "k--", lw=1.5, label="A* route")
    for name, t in traces.items():
        ax.plot(t["x"], t["y"], lw=1.5, label=f"{name} ({t['event']})")
    pad = 1.5
    ax.set_xlim(r[:, 0].min() - pad, r[:, 0].max() + pad)
    ax.set_ylim(r[:, 1].min() - pad, r[:, 1].max() + pad)
    ax.set_title(f"Evaluation route {cfg.command_route}: every controller's path")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _figure_training(names: list[str], path: Path) -> list[str]:
    """Overlay the shipped policies' training curves (their metrics.csv ships beside them)."""

    runs = []
    for n in names:
        if n in CLASSICAL:
            continue
        run = shipped_policy_path(n).parent / n
        if (run / "metrics.csv").exists():
            runs.append(run)
    if not runs:
        return []
    plot_training(runs, path)
    return [str(path)]
