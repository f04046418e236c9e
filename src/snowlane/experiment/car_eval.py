"""``snowlane eval --inputs car``: the 50-route protocol driven by the car's own stack.

Each route of the protocol (the same town, seed and conditions as ``snowlane eval``) is one HIL session run in
process (:func:`snowlane.hil.twin.run_inprocess`: the lock-step session's code, every message through the codecs),
from the route's start until it ends or ``max_route_s``: the HIL twin with its T265, servo and ESC (a reality's, or
the stock JetRacer's), and the car stack as ``snowlane hil car`` builds it (perception, the speed/pose filter, the
map aid at junctions, sharp curves and refused perceptions, the curve speed limit). This is what a car would drive;
``--inputs perceived+map`` approximates it in the env (raw perception outside junctions, the true map inside).
"""

from __future__ import annotations

from snowlane.eval.protocol import EvalConfig, evaluate_policy, route_place, route_row
from snowlane.hil.car import CarNodeConfig, build_stack
from snowlane.hil.twin import TwinConfig, TwinCore, run_inprocess


def car_route(cfg: EvalConfig, k: int) -> dict:
    """Route ``k`` of the protocol, driven by the car stack (:func:`snowlane.eval.protocol.route_row`'s keys)."""
    town, index, seed = route_place(cfg, k)
    twin = TwinConfig(town=town, seed=seed, duration_s=cfg.max_route_s, snow=cfg.snow,
                      friction=cfg.friction, hidden_markers=cfg.hidden_markers, reality=cfg.reality)
    car = CarNodeConfig(policy=cfg.policy, centerline_weights=cfg.centerline_weights,
                        camera_calibration=cfg.camera_calibration, desnow=cfg.desnow)
    core = TwinCore(twin)
    try:
        stack = build_stack(car)
        truths = run_inprocess(core, stack, int(round(cfg.max_route_s / core.dt)),
                               after_step=lambda truth, *_: core.episode > 0)  # the route ended: stop there
        at_junction = core.departures_at_junctions > 0
        name = core.env.town.name
    finally:
        core.close()
    last = {**truths[-1], "town": name}
    return route_row(index, seed, last, last["event"] or "time-limit", at_junction, [t["d"] for t in truths],
                     [t["v"] for t in truths], [t["steering_applied"] for t in truths])


def evaluate_on_car(cfg: EvalConfig) -> dict:
    """:func:`snowlane.eval.protocol.evaluate_policy` with every route driven by the car stack."""
    return evaluate_policy(cfg, route=car_route)


def evaluate(cfg: EvalConfig) -> dict:
    """The protocol as ``cfg.inputs`` asks: through the car stack for 'car', else in the env."""
    return evaluate_on_car(cfg) if cfg.inputs == "car" else evaluate_policy(cfg)
