"""The paper's validation protocol (Table II): 50 random A*-planned routes over the four towns.

Route ``k`` is town ``TOWN_NAMES[k % 4]`` with env seed ``EVALUATION_SEED_BASE + k`` (disjoint
from every training and validation seed, see :mod:`snowlane.seeds`); the seed draws the route,
the start, the snow, the hidden markers and the ice/oil patches. A lane departure or a
collision ends the route's episode and is counted; the next route starts from a valid start.
Routes run in parallel, one process per core.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from snowlane.agents.registry import checkpoint_path, make_policy
from snowlane.contract.metrics import lateral_metrics
from snowlane.eval.rollout import run_episode
from snowlane.logs.recording import RolloutRecorder, session_metadata
from snowlane.seeds import EVALUATION_SEED_BASE
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.reality import load_profile
from snowlane.sim.town import TOWN_NAMES
from snowlane.sim.wrappers import IMAGE_ABLATIONS, ActionDeadTime, ImageAblation, RandomActionPerturbation

INPUTS = ("truth", "perceived", "perceived+map", "modelled", "car")
"""What ``--inputs`` may name (see :attr:`EvalConfig.inputs`)."""


@dataclass(frozen=True)
class EvalConfig:
    """Arguments of ``snowlane eval``."""

    policy: str = "stanley"
    """A shipped name (ddpg, ar-ddpg, ar-rdpg, ar-cadpg, stanley, pure-pursuit) or a checkpoint path."""
    routes: int = 50
    """Number of routes (paper: 50)."""
    towns: str = ",".join(TOWN_NAMES)
    """Towns the routes cycle through."""
    friction: float = 0.5
    """Tyre-road friction (paper validation: 0.5)."""
    snow: str = "heavy"
    """Snow level."""
    hidden_markers: int = 2
    """Lane markers removed per route."""
    max_route_s: float = 90.0
    """Time limit per route (s)."""
    test_alpha: float = 0.0
    """Test-time action perturbation: executed = (1 - a) * action + a * uniform random action."""
    dead_time_s: float = 0.0
    """Actuator dead time added at test time (s)."""
    workers: int = 0
    """Parallel processes (0: one per core)."""
    seed_offset: int = 0
    """First route index (routes use EVALUATION_SEED_BASE + offset + k)."""
    inputs: str = "truth"
    """What state policies and baselines read: 'truth' (the twin's d, phi, c0..c3), 'perceived'
    (desnowing + centreline DCNN on the snowy camera frame, d and phi derived from the cubic) or
    'perceived+map' (perceived, but the route map inside junctions, where the camera cannot see
    which way the route turns) or 'modelled' (the truth turned into what a car's perception reports, by the
    perception error model of ``--perception-error``, fitted on its recorded frames; the map inside junctions) or
    'car' (the car's own stack drives each route, as in a HIL session: the HIL twin's T265, servo and ESC, and the
    car's perception, filter, map aid and curve speed limit)."""
    perception_error: str = ""
    """--inputs modelled: the perception error model (JSON, ``snowlane.transfer.perception_error``)."""
    record: str = ""
    """Folder to record every route into (route_NNN.mcap + .truth.mcap + .rrd); empty: no recording."""
    reality: str = ""
    """Reality profile the twin plays: 'twin', 'jetracer-tatami', 'random:<seed>' or a profile file (empty: plain)."""
    centerline_weights: str = ""
    """Perceived inputs: centreline DCNN weights (default: the shipped ones; 'snowlane fine-tune perception' writes
    adapted ones)."""
    camera_calibration: str = ""
    """Perceived inputs: the car camera's calibration (``snowlane camera calibrate``), so perception sees frames
    rectified to the twin's camera, as on the car."""
    desnow: bool = True
    """Perceived inputs: desnow each frame before the centreline DCNN (--no-desnow: the cheaper pipeline)."""
    image: str = "camera"
    """Image policies: what they see of the camera — 'camera', 'black' or 'shuffled' (its pixels in a fixed random
    order): does the policy use its image?"""
    hide_kinematics: bool = False
    """Image policies: d and phi set to 0 (the image and the speed alone)."""

    def validate(self) -> None:
        if self.routes <= 0:
            raise ValueError(f"routes must be positive, got {self.routes}")
        for name in ("friction", "max_route_s", "test_alpha", "dead_time_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)}")
        if not 0.0 <= self.test_alpha <= 1.0:
            raise ValueError(f"test_alpha must be in [0, 1], got {self.test_alpha}")
        if self.dead_time_s < 0:
            raise ValueError(f"dead_time_s must be >= 0, got {self.dead_time_s}")
        if self.image not in IMAGE_ABLATIONS:
            raise ValueError(f"image must be one of {', '.join(IMAGE_ABLATIONS)}, got {self.image!r}")
        if self.inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {', '.join(map(repr, INPUTS))}, got {self.inputs!r}")
        if self.inputs == "car":
            for name, off in (("test_alpha", 0.0), ("dead_time_s", 0.0), ("record", ""), ("image", "camera"),
                              ("hide_kinematics", False)):
                if getattr(self, name) != off:
                    raise ValueError(f"--inputs car: {name.replace('_', '-')} is not available (the car stack drives "
                                     f"as on the car; record a HIL session instead)")
        if (self.inputs == "modelled") != bool(self.perception_error):
            raise ValueError("--inputs modelled needs --perception-error FILE, and --perception-error needs --inputs modelled")
        if self.perception_error:
            from snowlane.sim.perception_error import PerceptionErrorModel

            PerceptionErrorModel.load(self.perception_error)
        if self.reality:
            load_profile(self.reality)


def _run_route(cfg: EvalConfig, k: int, policy) -> dict:

    town, index, seed = route_place(cfg, k)
    obs_mode = _observation_mode(cfg, policy)
    size = getattr(policy, "image_size", 64)
    env = LaneKeepingEnv(observation=obs_mode, town=town, friction=cfg.friction, snow=cfg.snow,
                         hidden_markers=cfg.hidden_markers, width=size, height=size,
                         max_episode_s=cfg.max_route_s, map_in_junctions=cfg.inputs in ("perceived+map", "modelled"),
                         perceived_kinematics=cfg.inputs in ("perceived", "perceived+map") and obs_mode == "image",
                         reality=cfg.reality,
                         camera_calibration=cfg.camera_calibration, centerline_weights=cfg.centerline_weights,
                         desnow=cfg.desnow)
    wrapped = env
    if cfg.inputs == "modelled":
        from snowlane.sim.perception_error import ModelledPerception, PerceptionErrorModel

        wrapped = ModelledPerception(wrapped, PerceptionErrorModel.load(cfg.perception_error))
    if cfg.image != "camera" or cfg.hide_kinematics:
        if obs_mode != "image":
            raise ValueError(f"--image {cfg.image} and --hide-kinematics apply to image policies; {cfg.policy} "
                             f"reads the {obs_mode} observation")
        wrapped = ImageAblation(wrapped, cfg.image, cfg.hide_kinematics, seed=EVALUATION_SEED_BASE + index)
    if cfg.dead_time_s > 0:
        wrapped = ActionDeadTime(wrapped, cfg.dead_time_s)
    if cfg.test_alpha > 0:
        wrapped = RandomActionPerturbation(wrapped, cfg.test_alpha, seed=EVALUATION_SEED_BASE + index)
    recorder = None
    if cfg.record:

        recorder = RolloutRecorder(cfg.record, f"route_{index:03d}", session_metadata(asdict(cfg), cfg.policy, seed,
                                                                                   checkpoint_path(cfg.policy)))

    try:
        log = run_episode(wrapped, policy, seed=seed, recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    info = log.last_info
    at_junction = bool(env.town.in_junction((info["x"], info["y"]), 0.5)[0])
    env.close()
    trunc = log.event == "time-limit"
    return route_row(index, seed, info, info["event"] or ("time-limit" if trunc else None), at_junction,
                     log.lateral_error_m, log.speed_mps, log.steering)


def route_place(cfg: EvalConfig, k: int) -> tuple[str, int, int]:
    """Route ``k``'s town, index (``k`` after ``seed_offset``) and env seed."""
    towns = [t.strip() for t in cfg.towns.split(",")]
    index = cfg.seed_offset + k
    return towns[index % len(towns)], index, EVALUATION_SEED_BASE + index


def route_row(index: int, seed: int, last: dict, event: str | None, at_junction: bool, lateral, speed,
              steering) -> dict:
    """One route's result: ``last`` has the route's final town, lane width, progress, length and position; the
    arrays are per step."""
    lat, steer = np.asarray(lateral, float), np.asarray(steering, float)
    return {"route": index, "seed": seed, "town": last["town"], **lateral_metrics(lat, last["lane_width_m"]),
            "distance_m": float(last["progress_m"]), "route_length_m": float(last["route_length_m"]),
            "completion": float(last["progress_m"] / last["route_length_m"]),
            "departure": int(event == "departure"), "departure_at_junction": int(event == "departure" and at_junction),
            "collision": int(event == "collision"), "stall": int(event == "stall"),
            "mean_speed_mps": float(np.mean(speed)),
            "steering_smoothness": float(np.sqrt(np.mean(np.diff(steer) ** 2))) if len(steer) > 1 else 0.0,
            "steps": len(lat), "event": event, "x": last["x"], "y": last["y"]}


def _observation_mode(cfg: EvalConfig, policy) -> str:
    """The env observation for ``policy`` under ``cfg.inputs`` (perceived inputs replace the state; an image
    policy keeps its image and gets perceived kinematics)."""
    if cfg.inputs in ("truth", "modelled") or policy.observation == "image":
        return policy.observation
    if policy.observation != "state":
        raise ValueError(f"--inputs perceived applies to state and image policies; {cfg.policy} reads "
                         f"the {policy.observation} observation")
    return "perceived"


def _worker(args) -> list[dict]:

    torch.set_num_threads(1)
    cfg, ks, route = args
    if route is not None:  # another driver of the routes (the car's stack: snowlane.experiment.car_eval)
        return [route(cfg, k) for k in ks]
    policy = make_policy(cfg.policy)
    return [_run_route(cfg, k, policy) for k in ks]


def bootstrap_ci(values: np.ndarray, seed: int = 0, resamples: int = 2000) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return (float(v.mean()), float(v.mean())) if len(v) else (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = v[rng.integers(len(v), size=(resamples, len(v)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


# two-sided 95 % Student t critical values by degrees of freedom (for CIs over a few training seeds)
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
        12: 2.179, 15: 2.131, 20: 2.086, 30: 2.042}


def t_interval(values) -> tuple[float, float]:
    """95 % Student-t interval of the mean (conservative df rounding down the table)."""
    v = np.asarray(values, float)
    n = len(v)
    if n < 2:
        return (float(v.mean()), float(v.mean())) if n else (math.nan, math.nan)
    t = _T95[max(k for k in _T95 if k <= n - 1)] if n - 1 <= 30 else 1.96
    half = t * float(v.std(ddof=1)) / math.sqrt(n)
    return float(v.mean() - half), float(v.mean() + half)


def evaluate_policy(cfg: EvalConfig, route=None) -> dict:
    """Run the protocol and aggregate; routes in parallel. ``route(cfg, k) -> dict``, when given, drives route
    ``k`` instead of the env (a module-level function: it goes to the worker processes), with :func:`route_row`'s
    keys.

    ``cfg.policy`` may list several checkpoints (comma-separated, e.g. the same algorithm trained
    with different seeds): each runs the same routes, and the result adds per-checkpoint rows and
    95 % Student-t intervals over checkpoints (``ci95_training_seeds``) beside the CIs over routes.
    """
    names = [n.strip() for n in cfg.policy.split(",") if n.strip()]
    if len(names) > 1:
        parts = [evaluate_policy(replace(cfg, policy=n), route) for n in names]
        pooled = aggregate(cfg, [r for part in parts for r in part["per_route"]])
        pooled["checkpoints"] = names
        pooled["per_checkpoint"] = [{k: part[k] for k in ("policy", "rmse_m", "nrmse", "std_m", "completion",
                                                          "departures", "departures_per_km", "stalls",
                                                          "failures_per_km")} for part in parts]
        pooled["ci95_training_seeds"] = {k: t_interval([part[k] for part in parts])
                                         for k in ("rmse_m", "nrmse", "std_m", "completion", "departures_per_km",
                                                   "failures_per_km")}
        for k in ("rmse_m", "nrmse", "std_m", "completion"):  # the mean over checkpoints of their means
            pooled[k] = float(np.mean([part[k] for part in parts]))
        return pooled
    cfg.validate()
    policy = make_policy(cfg.policy)  # fail fast (unknown name, bad checkpoint) before forking
    if route is None:
        _observation_mode(cfg, policy)
    workers = cfg.workers or os.cpu_count() or 1
    chunks = [list(range(i, cfg.routes, workers)) for i in range(min(workers, cfg.routes))]
    if workers == 1:
        per_route = _worker((cfg, list(range(cfg.routes)), route))
    else:
        with ProcessPoolExecutor(max_workers=len(chunks)) as pool:
            per_route = [r for part in pool.map(_worker, [(cfg, c, route) for c in chunks]) for r in part]
    per_route.sort(key=lambda r: r["route"])
    return aggregate(cfg, per_route)


def evaluate_controller(cfg: EvalConfig, policy) -> dict:
    """The protocol for a controller object rather than a name (e.g. a Stable-Baselines3 model wrapped as
    ``policy(obs) -> action`` with an ``observation`` attribute, 'state' or 'image', and optional ``reset()``):
    the same routes, seeds and aggregate as :func:`evaluate_policy`, in this process. ``cfg.policy`` only names
    it in the result."""
    cfg.validate()
    return aggregate(cfg, [_run_route(cfg, k, policy) for k in range(cfg.routes)])


def aggregate(cfg: EvalConfig, per_route: list[dict]) -> dict:
    col = lambda k: np.array([r[k] for r in per_route], float)  # noqa: E731
    km = col("distance_m").sum() / 1000.0
    track_mu = load_profile(cfg.reality).track.mu if cfg.reality else 0.0  # a profile's track sets its own
    out = {"policy": cfg.policy, "routes": len(per_route), "reality": cfg.reality or "none",
           "friction": track_mu or cfg.friction,
           "snow": cfg.snow,
           "hidden_markers": cfg.hidden_markers, "inputs": cfg.inputs, "image": cfg.image, "hide_kinematics": cfg.hide_kinematics,
           "test_alpha": cfg.test_alpha,
           "dead_time_s": cfg.dead_time_s,
           "seeds": [EVALUATION_SEED_BASE + cfg.seed_offset, EVALUATION_SEED_BASE + cfg.seed_offset + len(per_route) - 1]}
    ci = {}
    for k in ("rmse_m", "nrmse", "std_m", "completion", "mean_speed_mps", "steering_smoothness"):
        out[k] = float(col(k).mean())
        ci[k] = bootstrap_ci(col(k))
    out["ci95"] = ci
    out["departures"] = int(col("departure").sum())
    out["departures_at_junctions"] = int(col("departure_at_junction").sum())
    out["collisions"] = int(col("collision").sum())
    out["stalls"] = int(col("stall").sum())
    out["failures"] = out["departures"] + out["collisions"] + out["stalls"]  # every way a route ends short
    out["distance_km"] = km
    for k in ("departures", "collisions", "stalls", "failures"):
        out[f"{k}_per_km"] = out[k] / km if km > 0 else math.inf
    out["config"] = asdict(cfg)
    out["per_route"] = per_route
    return out


def format_table(res: dict) -> str:
    ci = res["ci95"]
    lines = [f"{res['policy']}: {res['routes']} routes, mu {res['friction']}, snow {res['snow']}, "
             f"inputs {res.get('inputs', 'truth')}, reality {res.get('reality', 'none')}, "
             f"seeds {res['seeds'][0]}..{res['seeds'][1]}",
             f"{'metric':<22}{'mean':>10}   95% CI",
             ]
    for k, label in (("rmse_m", "RMSE (m)"), ("nrmse", "nRMSE"), ("std_m", "sigma (m)"), ("completion", "completion"),
                     ("mean_speed_mps", "mean speed (m/s)"), ("steering_smoothness", "steering RMS change")):
        lines.append(f"{label:<22}{res[k]:>10.4f}   [{ci[k][0]:.4f}, {ci[k][1]:.4f}]")
    lines.append(f"{'departures':<22}{res['departures']:>10d}   ({res['departures_per_km']:.2f} per km over "
                 f"{res['distance_km'] * 1000:.0f} m; {res['departures_at_junctions']} inside junctions)")
    lines.append(f"{'collisions':<22}{res['collisions']:>10d}   ({res['collisions_per_km']:.2f} per km)")
    lines.append(f"{'stalls':<22}{res['stalls']:>10d}   ({res['stalls_per_km']:.2f} per km)")
    lines.append(f"{'failures':<22}{res['failures']:>10d}   ({res['failures_per_km']:.2f} per km: departures, "
                 "collisions and stalls)")
    if "per_checkpoint" in res:
        ts = res["ci95_training_seeds"]
        lines.append(f"over {len(res['per_checkpoint'])} checkpoints (95 % t-interval): RMSE [{ts['rmse_m'][0]:.4f}, "
                     f"{ts['rmse_m'][1]:.4f}] m, nRMSE [{ts['nrmse'][0]:.4f}, {ts['nrmse'][1]:.4f}]")
        for part in res["per_checkpoint"]:
            lines.append(f"  {part['policy']}: RMSE {part['rmse_m']:.4f} m, departures {part['departures']}")
    return "\n".join(lines)
