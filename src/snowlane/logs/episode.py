"""Recording twin episodes (drive, evaluation): the MCAP dataset and/or a rerun ``.rrd``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from snowlane.agents.common import file_hash
from snowlane.contract.camera import cubic_pixels, project_ground
from snowlane.contract.observation import state_vector
from snowlane.logs.recorder import SessionRecorder, StepRecord
from snowlane.logs.rerun_log import RerunRecorder


class EpisodeRecorder:
    """Hooks for :func:`snowlane.eval.rollout.run_episode`: ``begin``, ``step``, ``end``, ``close``."""

    def __init__(self, folder: str | Path, name: str, metadata: dict, mcap: bool = True, rrd: bool = True):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.mcap = SessionRecorder(self.folder / f"{name}.mcap", metadata) if mcap else None
        self.rrd = None
        if rrd:

            self.rrd = RerunRecorder(self.folder / f"{name}.rrd")

    def begin(self, env, info: dict, seed) -> None:
        e = env.unwrapped
        if self.mcap:
            self.mcap.start_episode(0.0, seed=seed, town=info["town"], route_length_m=info["route_length_m"])
        if self.rrd:
            self.rrd.log_scene(e.road_texture(), e.texture_frame, e.route.path.points()[::10], e.patches)

    def step(self, env, obs, action, info: dict, policy=None) -> None:
        e = env.unwrapped
        st = e.state
        pose = (st.x, st.y, st.yaw)
        frame = e.camera_image(snowy=True)
        coef = e.coefficients()
        inputs = np.asarray(obs, float) if not isinstance(obs, dict) else \
            state_vector(info["lateral_error_m"], info["heading_error_rad"], info["speed_mps"], coef)
        rewards = {k[len("reward_"):]: v for k, v in info.items() if k.startswith("reward_")}
        sent = np.asarray(action, float)[:2]
        applied = (info["steering"], info["throttle"])
        step = e.steps
        if self.mcap:
            truth = {"x": st.x, "y": st.y, "yaw": st.yaw, "vx": st.vx, "vy": st.vy, "yaw_rate": st.yaw_rate,
                     "d": info["lateral_error_m"], "phi": info["heading_error_rad"],
                     **{f"c{i}": float(c) for i, c in enumerate(coef)}}
            self.mcap.step(StepRecord(info["time_s"], step, (st.x, st.y, st.yaw, st.vx, st.vy, st.yaw_rate),
                                      tuple(sent), applied, inputs, rewards, frame, truth))
        if self.rrd:
            cam = e.cam
            ahead = e.route.path.slice(info["progress_m"], info["progress_m"] + 2.5).points()[::10]
            attention = policy.attention_map() if hasattr(policy, "attention_map") else None
            if attention is not None:
                attention = np.kron(attention, np.ones((cam.height // attention.shape[0],
                                                        cam.width // attention.shape[1])))
            perceived = getattr(e, "perceived", None)  # the 'perceived' observation mode's pipeline output
            perceived_px = desnowed = None
            if perceived is not None:
                perceived_px, desnowed = cubic_pixels(cam, perceived.coefficients), perceived.desnowed
            self.rrd.log_step(step, info["time_s"], image=frame, pose=pose,
                              lane={"d": info["lateral_error_m"], "phi": info["heading_error_rad"],
                                    "v": info["speed_mps"]},
                              command=sent, applied=applied, rewards=rewards,
                              centerline_true_px=project_ground(cam, pose, ahead),
                              centerline_perceived_px=perceived_px, desnowed=desnowed, attention=attention)

    def end(self, env, info: dict, reason) -> None:
        if self.mcap:
            self.mcap.end_episode(info["time_s"], reason)

    def close(self) -> None:
        if self.mcap:
            self.mcap.close()
        if self.rrd:
            self.rrd.close()


def session_metadata(config: dict, policy: str, seed, checkpoint: str | None = None) -> dict:
    return {"config": json.dumps(config), "policy": policy, "policy_sha256_16": file_hash(checkpoint),
            "seeds": json.dumps(seed), "device_profile": "twin (ideal devices)"}
