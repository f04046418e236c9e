"""``snowlane record``: collect drives for transfer, as a user with a real car would.

Each session is a recorded HIL session of the car stack against a reality the twin plays
(``--reality``); ``--excite`` puts the identification signal of :mod:`snowlane.real.excite` on the
policy's commands. Sessions run in one process by default (the same codecs, the lock-step
schedule, several times faster) or as the two Zenoh processes of ``snowlane hil session``
(``--transport zenoh``); both write the same ``session.mcap``. On the real car, ``snowlane hil car
--excite`` records through the same stack (see docs/transfer.md, also for ``--manual``).

Seeds: session k of a recording uses twin seed ``RECORD_SEED_BASE + 10_000 * seed + 1_000 * k``
(episodes count up from there), a range no training, evaluation or HIL session uses.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snowlane.hil.car import GAMEPAD, CarNodeConfig, build_stack
from snowlane.hil.driver import DriverConfig, EmulatedDriver
from snowlane.hil.session import SessionConfig, run_session
from snowlane.hil.twin import TwinConfig, TwinCore, run_inprocess
from snowlane.hil.twin_node import TwinNodeConfig
from snowlane.hil.twin_recording import CarView, TwinRecording, session_metadata
from snowlane.seeds import RECORD_SEED_BASE

TRANSPORTS = ("inprocess", "zenoh")


@dataclass(frozen=True)
class RecordConfig:
    """Arguments of ``snowlane record``."""

    reality: str = "jetracer-tatami"
    """The reality the twin plays ('jetracer-tatami', 'random:<seed>', a profile file)."""
    policy: str = "stanley"
    """The policy that drives (a shipped name, a checkpoint, 'stanley' or 'pure-pursuit')."""
    minutes: float = 5.0
    """Sim minutes of driving in all."""
    sessions: int = 1
    """Split the minutes over this many sessions (folders session-000, session-001, ...)."""
    out: str = "runs/record"
    excite: bool = False
    """Superimpose the identification signal on the policy's steering and throttle (straights only)."""
    manual: bool = False
    """A person drives (the gamepad; against an emulated reality, an emulated driver who sees the track) and
    --policy is not used; the car stack still perceives, excites and records as with a policy."""
    town: str = "alder"
    seed: int = 0
    """Recording seed (the twin's seeds follow from it; see the module doc)."""
    transport: str = "inprocess"
    """'inprocess' (one process, lock-step) or 'zenoh' (the two processes of 'hil session')."""
    car_id: str = "jetracer"
    inputs: str = "perception+map"
    desnow: bool = False
    """Desnow frames on the car (off, as the car's default)."""
    snow: str = "heavy"
    """Snowfall in the camera: none, light, heavy (the classical labeller that self-labels frames needs light snow)."""
    camera_calibration: str = ""
    """The car camera's calibration (``snowlane camera calibrate``): perception sees rectified frames."""
    centerline_weights: str = ""
    """The car's centreline weights (adapted ones from 'snowlane fine-tune perception'; empty: the shipped ones)."""
    hidden_markers: int = 2
    """Lane markers removed per route (the labeller needs both markings: 0 for perception data)."""
    rrd: bool = True
    """Also write each session's session.rrd (rerun's view; identification and fine-tuning read only session.mcap,
    and without it a recording costs ~40 % less; 'snowlane review' converts the MCAP instead)."""
    progress: bool = True

    def validate(self) -> None:
        if self.manual and self.transport != "inprocess":
            raise ValueError("--manual against an emulated reality needs --transport inprocess (the emulated driver "
                             "sits beside the twin); on the real car run 'snowlane hil car --policy gamepad'")
        if not (math.isfinite(self.minutes) and 0 < self.minutes <= 600):
            raise ValueError(f"minutes must be in (0, 600], got {self.minutes}")
        if not 1 <= self.sessions <= 100:
            raise ValueError(f"sessions must be in [1, 100], got {self.sessions}")
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")
        if not 0 <= self.seed < 10_000:
            raise ValueError(f"seed must be in [0, 10000) to stay in the recording seed range, got {self.seed}")

    def twin(self, k: int) -> TwinConfig:
        return TwinConfig(town=self.town, seed=RECORD_SEED_BASE + 10_000 * self.seed + 1_000 * k, snow=self.snow,
                          hidden_markers=self.hidden_markers,
                          duration_s=60.0 * self.minutes / self.sessions, reality=self.reality)

    def car(self, k: int) -> CarNodeConfig:
        return CarNodeConfig(policy=GAMEPAD if self.manual else self.policy, car_id=self.car_id, inputs=self.inputs, desnow=self.desnow,
                             excite=self.excite, excite_seed=10_000 * self.seed + k, debug_images=True, rt_priority=0,
                             camera_calibration=self.camera_calibration, centerline_weights=self.centerline_weights)


def record(cfg: RecordConfig) -> dict:
    """Record ``cfg.sessions`` sessions; their summaries and paths."""
    cfg.validate()
    out = Path(cfg.out)
    rows = []
    for k in range(cfg.sessions):
        folder = out / f"session-{k:03d}"
        twin, car = cfg.twin(k), cfg.car(k)
        t0 = time.monotonic()
        if cfg.transport == "zenoh":
            s = run_session(twin, TwinNodeConfig(record=str(folder), rrd=cfg.rrd, car_id=cfg.car_id, progress=cfg.progress,
                                           rt_priority=0),
                            car, SessionConfig(), quiet=not cfg.progress)
            row = {"recording": s["recording"], "sim_s": s["sim_s"], "episodes": s["episodes"],
                   "departures": s["departures"], "distance_m": s["distance_m"]}
        else:
            row = record_inprocess(twin, car, folder, cfg.progress, rrd=cfg.rrd)
        row["wall_s"] = round(time.monotonic() - t0, 1)
        rows.append(row)
    return {"sessions": rows, "out": str(out), "minutes": cfg.minutes, "reality": cfg.reality,
            "policy": "manual" if cfg.manual else cfg.policy,
            "excite": cfg.excite}


def record_inprocess(twin: TwinConfig, car: CarNodeConfig, folder: Path, progress: bool = False,
                     rrd: bool = True) -> dict:
    """One session in one process (:func:`snowlane.hil.twin.run_inprocess`) into ``folder`` (``rrd``: with its
    session.rrd)."""
    core = TwinCore(twin)
    driver = EmulatedDriver(core.env, DriverConfig(seed=twin.seed)) if car.policy == GAMEPAD else None
    stack = build_stack(car, gamepad=driver)
    node = {"car_id": car.car_id, "clock": "lockstep", "transport": "inprocess", "record": str(folder)}
    seen, truth_meta = session_metadata(core, node)
    rec = TwinRecording(str(folder), seen, core, truth_meta, rrd=rrd)
    rec.rec.mcap.main.w.add_metadata("car", {"policy": car.policy, "inputs": car.inputs, "desnow": str(car.desnow), "excite": str(car.excite),
                                              "car_id": car.car_id})
    steps = int(round(twin.duration_s / core.dt))
    view = CarView()
    state = {"episode": core.episode, "shown": time.monotonic()}

    def after(truth: dict, frame, stamp: float, coef: np.ndarray, st) -> None:
        view.inputs = st.last_inputs
        p = st.last_perceived
        view.desnowed = p.desnowed if p is not None and frame is not None else None
        rec.step(truth, frame, coef, view, None, stamp if frame is not None else None)
        if core.episode != state["episode"]:
            state["episode"] = core.episode
            rec.new_episode(truth["event"])
        if progress and time.monotonic() - state["shown"] > 2.0:
            state["shown"] = time.monotonic()
            print(f"  {folder.name}: t {core.t:6.1f}/{twin.duration_s:.0f} s  episode {core.episode}  "
                  f"departures {core.events['departure']}", file=sys.stderr, flush=True)

    try:
        run_inprocess(core, stack, steps, after)
        paths = rec.close("duration")
    finally:
        core.close()
    s = core.summary()
    return {"recording": paths["recording"], "sim_s": s["sim_s"], "episodes": s["episodes"],
            "departures": s["departures"], "distance_m": round(s["distance_m"], 2),
            "excited_steps": stack.exciter.steps if stack.exciter is not None else 0, "steps": s["steps"]}


def format_record(r: dict) -> str:
    lines = [f"recorded {r['minutes']:g} min against {r['reality']} with {r['policy']}"
             f"{' + excitation' if r['excite'] else ''} into {r['out']}"]
    for row in r["sessions"]:
        lines.append(f"  {row['recording']}: {row['sim_s']:.0f} s sim, {row['episodes']} episode(s), "
                     f"{row['departures']} departure(s), {row['distance_m']:.1f} m, {row['wall_s']:.0f} s wall")
    lines.append(f"next: snowlane data info {r['out']}   snowlane identify {r['out']} --out calibrated.json")
    return "\n".join(lines)
