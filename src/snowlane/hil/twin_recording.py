"""What the twin node records of a HIL session: ``session.mcap`` holds what the car saw and sent (camera,
T265, its commands, its perceived inputs and the reward terms it can compute), ``session.truth.mcap``
the twin's truth, ``session.rrd`` both for review. Written through :class:`snowlane.logs.recording.Recording`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from snowlane.contract.camera import cubic_pixels
from snowlane.contract.observation import STATE_DIM
from snowlane.hil.twin import TwinCore
from snowlane.logs.recorder import StepRecord
from snowlane.logs.recording import Recording
from snowlane.sim.task import LaneKeepingTask, car_side_outcome


@dataclass
class CarView:
    """What the twin node heard from the car (its status, inputs and debug images), newest first."""

    inputs: np.ndarray = field(default_factory=lambda: np.zeros(STATE_DIM, np.float32))
    """The car's policy inputs [d, phi, v, c0..c3] as it perceived them."""
    status: dict = field(default_factory=dict)
    desnowed: np.ndarray | None = None
    attention: np.ndarray | None = None
    """uint8 attention map (0-255)."""


def session_metadata(core: TwinCore, node: dict) -> tuple[dict, dict]:
    """(what ``session.mcap`` says of its session, what only the truth file holds). A user with a real car
    knows the session (town, seeds, car id, the node's settings); the devices and the profile are truth."""
    c = core.cfg
    seen = {"source": "hil", "car_id": node.get("car_id", ""), "node": node,
            "session": {k: getattr(c, k) for k in ("town", "seed", "snow", "hidden_markers", "duration_s", "camera_size")}}
    truth = {"twin": dataclasses.asdict(c), "reality": core.reality.to_dict() if core.reality else None}
    return seen, truth


class TwinRecording:
    """The session recording of one twin node; ``step`` after every control period."""

    def __init__(self, folder: str, metadata: dict, core: TwinCore, truth_metadata: dict | None = None,
                 rrd: bool = True):
        self.core = core
        e = core.env
        self.rec = Recording(folder, "session", metadata, rrd=rrd, truth_metadata=truth_metadata)
        self.rec.begin_episode(0.0, e, town=core.cfg.town, seed=core.cfg.seed)
        self.reward_task = LaneKeepingTask(e.config.reward, e.town.lane_width_m, e.config.car.width_m,
                                           e.town.lane_width_m / 2, core.dt)
        self.prev_action = np.zeros(2)
        self.car_meta_written, self.car_trips, self.drops_seen = False, 0, {}
        self.last_pose = None

    def sent_command(self) -> tuple[float, float]:
        """The car's latest command in JetRacer units (its servo/ESC values over the nominal gains)."""
        a = self.core.cfg.actuators
        return self.core.cmd[0] / a.nominal_steering_gain, self.core.cmd[1] / a.nominal_throttle_gain

    def car_rewards(self, inputs: np.ndarray) -> dict:
        """Reward terms the car can compute itself: from its perceived d, phi, estimated v and its commands
        (the twin's task formula fed the car's inputs instead of the truth)."""
        action = np.array(self.sent_command())
        out = car_side_outcome(self.reward_task, inputs[0], inputs[1], inputs[2], action, self.prev_action,
                               self.core.steps)
        self.prev_action = action
        return out.terms

    def step(self, truth: dict, frame: np.ndarray | None, true_coef: np.ndarray, car: CarView, latency_ms,
             frame_stamp_s: float | None = None) -> None:
        """The period that ``core.step`` just ran: the frame it began with (None: dropped), the command it
        executed (in effect from the period's start) and the T265 samples that reach the car at its end."""
        core = self.core
        p = core.poses[-1] if core.poses else self.last_pose
        self.last_pose = p
        odom = (p.x, p.y, p.yaw, p.vx, p.vy, p.yaw_rate) if p else (0.0,) * 6
        inp = car.inputs
        rec = StepRecord(
            sim_time_s=core.t, step=core.steps, odom=odom, cmd_sent=self.sent_command(), cmd_applied=core.applied,
            inputs=inp, reward_terms=self.car_rewards(inp), frame=frame, t265=list(core.poses),
            frame_stamp_s=frame_stamp_s, cmd_stamp_s=core.t - core.dt,
            truth={k: float(truth[k]) for k in ("x", "y", "yaw", "v", "d", "phi")} | {"vx": truth["v"], "vy": 0.0,
                                                                                     "yaw_rate": 0.0}
            | {f"c{i}": float(c) for i, c in enumerate(true_coef)})  # the frame's true centreline, for scoring
        cam = core.env.cam
        self.rec.step(rec, camera=cam, pose=(truth["x"], truth["y"], truth["yaw"]),
                      lane={"d": truth["d"], "phi": truth["phi"], "v": truth["v"], "d_perceived": inp[0],
                            "phi_perceived": inp[1], "v_estimated": inp[2]},
                      true_px=cubic_pixels(cam, true_coef), perceived_coef=inp[3:7], desnowed=car.desnowed,
                      attention=None if car.attention is None else car.attention.astype(np.float32) / 255,
                      latency_ms=latency_ms, confidence=p.confidence if p else 0.0)

    def new_episode(self, event: str | None) -> None:
        core = self.core
        self.rec.end_episode(core.t, event)
        self.rec.begin_episode(core.t, core.env, step=core.steps + 1, seed=core.cfg.seed + core.episode)

    def events(self, failsafe_before: int, car_status: dict, twin_drops: dict) -> None:
        """Failsafe trips, the car's watchdog trips and message drops, as recording events."""
        rec, core, car = self.rec, self.core, car_status
        if len(core.failsafe_trips) > failsafe_before:
            rec.event("failsafe", core.t, **core.failsafe_trips[-1])
        if car.get("policy") and not self.car_meta_written:
            self.car_meta_written = True
            rec.mcap.main.w.add_metadata("car", {k: str(car.get(k, "")) for k in ("policy", "policy_sha256", "inputs", "desnow")})
        trips = int(car.get("watchdog_trips") or 0)
        if trips > self.car_trips:
            rec.event("watchdog", core.t, reason=car.get("watchdog"), trips=trips)
            self.car_trips = trips
        drops = {**{f"twin:{k}": v for k, v in twin_drops.items()},
                 **{f"car:{k}": v for k, v in (car.get("drops") or {}).items()}}
        new = {k: v - self.drops_seen.get(k, 0) for k, v in drops.items() if v > self.drops_seen.get(k, 0)}
        if new:
            rec.event("drop", core.t, **new)
            self.drops_seen = drops

    def close(self, ended: str) -> dict:
        """End the last episode, close the files; their paths for the summary."""
        self.rec.end_episode(self.core.t, ended)
        self.rec.close()
        return {"recording": str(self.rec.mcap.path), "rrd": str(self.rec.rrd.path) if self.rec.rrd else None}
