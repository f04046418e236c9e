"""``snowlane eval --inputs car``: the 50-route protocol driven by the car's own stack.

Each route of the protocol (the same town, seed and conditions as ``snowlane eval``) is one HIL session run in
process (:func:`snowlane.hil.twin.run_inprocess`: the lock-step session's code, every message through the codecs),
from the route's start until it ends or ``max_route_s``: the HIL twin with its T265, servo and ESC (a reality's, or
the stock JetRacer's), and the car stack as ``snowlane hil car`` builds it (perception, the speed/pose filter, the
map aid at junctions, sharp curves and refused perceptions, the curve speed limit). This is what a car would drive;
``--inputs perceived+map`` approximates it in the env (raw perception outside junctions, the true map inside).
"""

from __future__ import annotations

import numpy as np

from snowlane.contract.metrics import lateral_metrics
from snowlane.eval.protocol import EvalConfig, evaluate_policy
from snowlane.hil.car import CarNodeConfig, build_stack
from snowlane.hil.twin import TwinConfig, TwinCore, run_inprocess
from snowlane.seeds import EVALUATION_SEED_BASE


def car_route(cfg: EvalConfig, k: int) -> dict:
    """Route ``k`` of the protocol, driven by the car stack; the keys of ``snowlane.eval.protocol._run_route``."""
    towns = [t.strip() for t in cfg.towns.split(",")]
    index = cfg.seed_offset + k
    seed = EVALUATION_SEED_BASE + index
    twin = TwinConfig(town=towns[index % len(towns)], seed=seed, duration_s=cfg.max_route_s, snow=cfg.snow,
                      friction=cfg.friction, hidden_markers=cfg.hidden_markers, reality=cfg.reality)
    car = CarNodeConfig(policy=cfg.policy, centerline_weights=cfg.centerline_weights,
                        camera_calibration=cfg.camera_calibration, desnow=cfg.desnow)
    core = TwinCore(twin)
    try:
        stack = build_stack(car)
        truths = run_inprocess(core, stack, int(round(cfg.max_route_s / core.dt)),
                               after_step=lambda truth, *_: core.episode > 0)  # the route ended: stop there
        at_junction = core.departures_at_junctions > 0
        town = core.env.town.name
    finally:
        core.close()
    last = truths[-1]
    lat = np.array([t["d"] for t in truths])
    steer = np.array([t["steering_applied"] for t in truths])
    event = last["event"] or "time-limit"
    return {"route": index, "seed": seed, "town": town, **lateral_metrics(lat, last["lane_width_m"]),
            "distance_m": float(last["progress_m"]), "route_length_m": float(last["route_length_m"]),
            "completion": float(last["progress_m"] / last["route_length_m"]),
            "departure": int(event == "departure"), "departure_at_junction": int(event == "departure" and at_junction),
            "collision": int(event == "collision"), "stall": int(event == "stall"),
            "mean_speed_mps": float(np.mean([t["v"] for t in truths])),
            "steering_smoothness": float(np.sqrt(np.mean(np.diff(steer) ** 2))) if len(steer) > 1 else 0.0,
            "steps": len(truths), "event": event, "x": last["x"], "y": last["y"]}


def evaluate_on_car(cfg: EvalConfig) -> dict:
    """:func:`snowlane.eval.protocol.evaluate_policy` with every route driven by the car stack."""
    return evaluate_policy(cfg, route=car_route)
