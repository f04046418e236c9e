"""The lane-keeping task: reward terms and termination, from car state and route projection.

Reward per control step (every term is also reported in ``info`` as ``reward_<name>``)::

    r = w_progress * p(ds / (v_ref * dt))                   progress: p(q) = q up to v_ref, then 1 - k_over (q - 1)
      - w_lateral * (d / (W/2))^2                           lateral deviation
      - w_heading * (1 - cos(phi))                          heading error
      - lambda1 * ||a_t - a_{t-1}||^2                       jerky control (smoothness, paper)
      - lambda2 * throttle_t^2                              excessive throttle (paper)
      - w_edge * clip((|d| - d_safe) / (W/2 - d_safe), 0, 1)  unsafe: a wheel on the marking
      - w_slip * min(|beta| / beta_max, 1)                  unsafe: the car slides
      - w_standstill * [v < stall_speed]                    standing still
      - w_failure * [lane departure, collision or stall]    terminal

with ``d`` the lateral error, ``phi`` the heading error, ``W`` the lane width,
``d_safe = W/2 - car_width/2`` and ``beta`` the body side-slip angle. Standing still costs
``w_standstill`` per step and a stall (slower than ``stall_speed_mps`` for ``stall_s``) ends the
episode like a departure: with gamma = 0.95 a terminal penalty 4 s away is worth almost nothing,
and without the per-step cost standing still is a safe local optimum that DDPG agents find.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from snowlane.sim.car import CarState
from snowlane.sim.route import Projection


@dataclass(frozen=True)
class RewardConfig:
    w_progress: float = 1.0
    """Weight of progress, normalised so driving at ``v_ref_mps`` earns 1 per step; faster earns less
    (otherwise the agent learns to race at full throttle and accept the departure penalty)."""
    overspeed: float = 1.0
    """k_over: progress reward lost per unit of speed ratio above ``v_ref_mps``."""
    v_ref_mps: float = 1.0
    """Reference speed (m/s) (1:10 of 36 km/h)."""
    w_lateral: float = 1.0
    """Weight of the squared normalised lateral error."""
    w_heading: float = 0.5
    """Weight of 1 - cos(heading error)."""
    smoothness: float = 0.1
    """lambda1 of the paper: weight of the squared action change."""
    throttle: float = 0.05
    """lambda2 of the paper: weight of the squared throttle."""
    w_edge: float = 1.0
    """Weight of driving with a wheel on the lane marking."""
    w_slip: float = 0.5
    """Weight of side-slip."""
    slip_max_rad: float = 0.3
    """Side-slip at which the slip penalty saturates (rad)."""
    w_failure: float = 20.0
    """Penalty on a lane departure, collision or stall."""
    w_standstill: float = 1.0
    """Per-step cost of moving slower than ``stall_speed_mps``."""
    stall_speed_mps: float = 0.1
    """Below this speed the car counts as stalled (m/s)."""
    stall_s: float = 2.0
    """Stalling this long (after the first ``stall_s`` of the episode) ends it (s)."""


@dataclass(frozen=True)
class StepOutcome:
    reward: float
    terms: dict[str, float]
    terminated: bool
    event: str | None
    """'departure', 'collision', 'stall', 'goal' or None."""


def _progress(ratio: float, overspeed: float) -> float:
    """q up to 1 (v_ref), then falling by ``overspeed`` per unit above it."""
    return ratio if ratio <= 1.0 else 1.0 - overspeed * (ratio - 1.0)


class LaneKeepingTask:
    """Computes reward and termination; knows nothing of PyBullet."""

    def __init__(self, reward: RewardConfig, lane_width_m: float, car_width_m: float,
                 departure_m: float, control_dt_s: float):
        self.cfg = reward
        self.half = lane_width_m / 2
        self.safe = self.half - car_width_m / 2
        self.departure_m = departure_m
        self.dt = control_dt_s
        self.slow_steps = 0

    def outcome(self, proj: Projection, state: CarState, progress_delta_m: float, action: np.ndarray,
                prev_action: np.ndarray, at_goal: bool, step: int = 0) -> StepOutcome:
        c = self.cfg
        d, phi = proj.lateral_m, proj.heading_rad
        stall_steps = int(round(c.stall_s / self.dt))
        self.slow_steps = self.slow_steps + 1 if state.vx < c.stall_speed_mps and step >= stall_steps else 0
        event = None
        if state.up_z < 0.5:
            event = "collision"  # tipped over / hit something hard
        elif abs(d) > self.departure_m:
            event = "departure"
        elif at_goal:
            event = "goal"
        elif self.slow_steps >= stall_steps:
            event = "stall"
        failed = event in ("collision", "departure", "stall")
        da = action - prev_action
        terms = {
            "progress": c.w_progress * _progress(progress_delta_m / (c.v_ref_mps * self.dt), c.overspeed),
            "lateral": -c.w_lateral * (d / self.half) ** 2,
            "heading": -c.w_heading * (1.0 - math.cos(phi)),
            "smoothness": -c.smoothness * float(da[0] * da[0] + da[1] * da[1]),
            "throttle": -c.throttle * float(action[1]) ** 2,
            "edge": -c.w_edge * min(max((abs(d) - self.safe) / (self.half - self.safe), 0.0), 1.0),
            "slip": -c.w_slip * min(abs(state.slip_angle) / c.slip_max_rad, 1.0),
            "standstill": -c.w_standstill if state.vx < c.stall_speed_mps else 0.0,
            "failure": -c.w_failure if failed else 0.0,
        }
        return StepOutcome(float(sum(terms.values())), terms, event is not None, event)


def car_side_outcome(task: LaneKeepingTask, d: float, phi: float, v: float, action: np.ndarray,
                     prev_action: np.ndarray, step: int) -> StepOutcome:
    """The task's reward as the car computes it itself: fed its perceived d and phi and its estimated v (no
    slip, no goal: it sees neither), its progress taken as v cos(phi) over the control period."""
    proj = SimpleNamespace(lateral_m=float(d), heading_rad=float(phi))
    state = SimpleNamespace(vx=float(v), up_z=1.0, slip_angle=0.0)
    return task.outcome(proj, state, float(v) * math.cos(float(phi)) * task.dt, action, prev_action, False, step)
