"""Writing one session step by step: the MCAP dataset (+ its truth file) and the rerun ``.rrd`` together.

:class:`Recording` is the one writer behind every twin-side recording: the HIL twin node
(``session.mcap``/``.rrd``) and recorded rollouts (``snowlane drive``, ``snowlane eval --record``,
through :class:`RolloutRecorder`). Each step is a :class:`~snowlane.logs.recorder.StepRecord` (what
goes into the MCAP) plus what only the ``.rrd`` shows (the pose on the map, overlays, debug images).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from snowlane.agents.common import file_hash
from snowlane.contract.camera import cubic_pixels, project_ground
from snowlane.contract.observation import state_vector
from snowlane.logs.recorder import SessionRecorder, StepRecord
from snowlane.logs.rerun_log import RerunRecorder


class Recording:
    """``folder/name.mcap`` (+ ``.truth.mcap``) and/or ``folder/name.rrd``; a context manager."""

    def __init__(self, folder: str | Path, name: str, metadata: dict, mcap: bool = True, rrd: bool = True,
                 truth_metadata: dict | None = None):
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.mcap = SessionRecorder(folder / f"{name}.mcap", metadata, truth_metadata=truth_metadata) if mcap else None
        self.rrd = RerunRecorder(folder / f"{name}.rrd") if rrd else None

    def begin_episode(self, sim_time_s: float, env, step: int = 0, **info) -> None:
        """A new episode of the twin ``env`` whose first recorded step is ``step`` (its town, route and patches go
        to the ``.rrd`` map from that step on)."""
        if self.mcap:
            self.mcap.start_episode(sim_time_s, **info)
        if self.rrd:
            e = env.unwrapped
            self.rrd.log_scene(e.road_texture(), e.texture_frame, e.route.path.points()[::10], e.patches,
                               step=step, sim_time_s=sim_time_s)
            self.rrd.log_event("episode_start", sim_time_s, step=step, **info)

    def end_episode(self, sim_time_s: float, reason: str | None) -> None:
        if self.mcap:
            self.mcap.end_episode(sim_time_s, reason)
        if self.rrd:
            self.rrd.log_event("episode_end", sim_time_s, reason=reason or "not given")

    def event(self, kind: str, sim_time_s: float, **data) -> None:
        if self.mcap:
            self.mcap.event(kind, sim_time_s, **data)
        if self.rrd:
            self.rrd.log_event(kind, sim_time_s, **data)

    def step(self, rec: StepRecord, *, camera, pose, lane: dict, true_px: np.ndarray,
             perceived_coef=None, desnowed=None, attention=None, latency_ms=None, confidence=None) -> None:
        """One control step: ``rec`` into the MCAP; with the overlays (``true_px``: the true centreline in
        image pixels; ``perceived_coef``: the car's cubic; ``attention``: a map in [0, 1]) into the ``.rrd``."""
        if self.mcap:
            self.mcap.step(rec)
        if self.rrd:
            self.rrd.log_step(rec.step, rec.sim_time_s, image=rec.frame, pose=pose, lane=lane, command=rec.cmd_sent,
                              applied=rec.cmd_applied, rewards=rec.reward_terms, centerline_true_px=true_px,
                              centerline_perceived_px=None if perceived_coef is None else cubic_pixels(camera, perceived_coef),
                              desnowed=desnowed, attention=attention, latency_ms=latency_ms, confidence=confidence)

    def close(self) -> None:
        if self.mcap:
            self.mcap.close()
        if self.rrd:
            self.rrd.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RolloutRecorder:
    """Hooks for :func:`snowlane.eval.rollout.run_episode` (``begin``, ``step``, ``end``, ``close``) that
    write a :class:`Recording`: the env's own view of each step, with the truth from the twin."""

    def __init__(self, folder: str | Path, name: str, metadata: dict, mcap: bool = True, rrd: bool = True):
        self.recording = Recording(folder, name, metadata, mcap, rrd)

    def begin(self, env, info: dict, seed) -> None:
        self.recording.begin_episode(0.0, env, seed=seed, town=info["town"], route_length_m=info["route_length_m"])

    def step(self, env, obs, action, info: dict, policy=None) -> None:
        e = env.unwrapped
        st = e.state
        pose = (st.x, st.y, st.yaw)
        coef = e.coefficients()
        inputs = np.asarray(obs, float) if not isinstance(obs, dict) else \
            state_vector(info["lateral_error_m"], info["heading_error_rad"], info["speed_mps"], coef)
        truth = {"x": st.x, "y": st.y, "yaw": st.yaw, "vx": st.vx, "vy": st.vy, "yaw_rate": st.yaw_rate,
                 "d": info["lateral_error_m"], "phi": info["heading_error_rad"],
                 **{f"c{i}": float(c) for i, c in enumerate(coef)}}
        rec = StepRecord(info["time_s"], e.steps, (st.x, st.y, st.yaw, st.vx, st.vy, st.yaw_rate),
                         tuple(np.asarray(action, float)[:2]), (info["steering"], info["throttle"]), inputs,
                         {k[len("reward_"):]: v for k, v in info.items() if k.startswith("reward_")},
                         e.camera_image(snowy=True), truth)
        ahead = e.route.path.slice(info["progress_m"], info["progress_m"] + 2.5).points()[::10]
        perceived = getattr(e, "perceived", None)  # the 'perceived' observation mode's pipeline output
        self.recording.step(rec, camera=e.cam, pose=pose,
                     lane={"d": info["lateral_error_m"], "phi": info["heading_error_rad"], "v": info["speed_mps"]},
                     true_px=project_ground(e.cam, pose, ahead),
                     perceived_coef=None if perceived is None else perceived.coefficients,
                     desnowed=None if perceived is None else perceived.desnowed,
                     attention=policy.attention_map() if hasattr(policy, "attention_map") else None)

    def end(self, env, info: dict, reason) -> None:
        self.recording.end_episode(info["time_s"], reason)

    def close(self) -> None:
        self.recording.close()


def session_metadata(config: dict, policy: str, seed, checkpoint: str | None = None) -> dict:
    return {"config": json.dumps(config), "policy": policy, "policy_sha256_16": file_hash(checkpoint),
            "seeds": json.dumps(seed), "device_profile": "twin (ideal devices)"}
