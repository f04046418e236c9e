"""The demo drive: a classical controller through a snowy town, with a picture and the RMSE."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from snowlane.agents.classical import CONTROLLERS
from snowlane.contract.metrics import lateral_metrics
from snowlane.eval.rollout import EpisodeLog, run_episode
from snowlane.logs.recording import RolloutRecorder, session_metadata
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.reality import load_profile


@dataclass(frozen=True)
class DriveConfig:
    """Arguments of ``snowlane drive``."""

    controller: str = "stanley"
    """'stanley' or 'pure-pursuit'."""
    town: str = "maple"
    """Town name (see ``snowlane towns``)."""
    snow: str = "heavy"
    """'none', 'light' or 'heavy'."""
    friction: float = 0.5
    """Tyre-road friction (the paper's validation value)."""
    seed: int = 7
    """Episode seed (route, start, snow, patches)."""
    max_steps: int = 1800
    """Stop after this many control steps (60 s at 30 Hz)."""
    out: str = "runs/drive"
    """Output folder for drive.png and summary.json."""
    record: bool = False
    """Also write drive.mcap (+ .truth.mcap) and drive.rrd into the output folder."""
    reality: str = ""
    """Reality profile the twin plays: 'twin', 'jetracer-tatami', 'random:<seed>' or a profile file (empty: plain)."""

    def validate(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}: choose one of {sorted(CONTROLLERS)}")
        if self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if self.reality:
            load_profile(self.reality)


def drive(cfg: DriveConfig) -> dict:
    """Run the drive, write ``drive.png`` and ``summary.json`` into ``cfg.out``; return the summary."""
    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = CONTROLLERS[cfg.controller]()
    env = LaneKeepingEnv(render_mode="rgb_array", observation="state", town=cfg.town, snow=cfg.snow,
                         friction=cfg.friction, width=224, height=224, reality=cfg.reality)
    try:
        recorder = None
        if cfg.record:

            recorder = RolloutRecorder(out, "drive", session_metadata(dataclasses.asdict(cfg), cfg.controller, cfg.seed))
        try:
            log = run_episode(env, policy, seed=cfg.seed, max_steps=cfg.max_steps, recorder=recorder)
        finally:
            if recorder is not None:
                recorder.close()
        # re-run the same seed for camera snapshots: the episode is bit-for-bit the same
        frames = _snapshots(env, policy, cfg.seed, log.steps)
        picture = _picture(env, log, frames)
    finally:
        env.close()
    cv2.imwrite(str(out / "drive.png"), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    summary = {
        "controller": cfg.controller, "town": cfg.town, "snow": cfg.snow, "friction": cfg.friction,
        "seed": cfg.seed, "steps": log.steps, "event": log.event,
        "distance_m": round(log.progress_m, 3), "route_length_m": round(log.route_length_m, 3),
        "mean_speed_mps": round(float(np.mean(log.speed_mps)), 3),
        **{k: round(v, 4) for k, v in lateral_metrics(np.array(log.lateral_error_m), log.lane_width_m).items()},
        "picture": str(out / "drive.png"), "config": dataclasses.asdict(cfg),
        "recordings": [str(out / f) for f in ("drive.mcap", "drive.rrd")] if cfg.record else [],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _snapshots(env: LaneKeepingEnv, policy, seed: int, steps: int, count: int = 3) -> list[np.ndarray]:
    want = set(np.linspace(0, max(steps - 1, 0), count).astype(int).tolist())
    obs, _ = env.reset(seed=seed)
    frames = []
    for t in range(steps):
        if t in want:
            frames.append(env.render())
        obs, _, term, trunc, _ = env.step(policy(obs))
        if term or trunc:
            break
    return frames


def _picture(env: LaneKeepingEnv, log: EpisodeLog, frames: list[np.ndarray]) -> np.ndarray:
    """Town map with route (blue) and driven path (red) beside chase-view snapshots."""
    tex = env.road_texture()
    frame = env.texture_frame
    side = 960
    scale = side / max(tex.shape[:2])
    top = cv2.resize(tex, (int(tex.shape[1] * scale), int(tex.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    top = np.ascontiguousarray(top)

    def px(xy):
        return np.round(frame.to_pixels(xy) * scale).astype(np.int32)

    cv2.polylines(top, [px(env.route.path.points()[::20])], False, (30, 90, 230), 3, cv2.LINE_AA)
    cv2.polylines(top, [px(np.stack([log.x, log.y], 1))], False, (230, 30, 30), 2, cv2.LINE_AA)
    for q in env.patches:
        c = px(np.array([q.x, q.y]))
        cv2.circle(top, (int(c[0]), int(c[1])), max(2, int(q.radius_m / frame.texel_m * scale)), (150, 50, 200), 2)
    start = px(np.array(env.route.path.points()[0]))
    cv2.circle(top, (int(start[0]), int(start[1])), 8, (20, 160, 20), -1)
    m = lateral_metrics(np.array(log.lateral_error_m), log.lane_width_m)
    lines = [f"{env.town.name}  snow={env.config.snow}  mu={env.config.friction}",
             f"RMSE {m['rmse_m'] * 100:.1f} cm  nRMSE {m['nrmse']:.3f}  end: {log.event}",
             "blue: A* route  red: driven path  purple: ice/oil"]
    for i, text in enumerate(lines):
        cv2.putText(top, text, (10, 26 + 24 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.65, (10, 10, 10), 2, cv2.LINE_AA)
    if frames:
        strip = np.concatenate(frames, axis=0)
        h = top.shape[0]
        strip = cv2.resize(strip, (int(strip.shape[1] * h / strip.shape[0]), h), interpolation=cv2.INTER_AREA)
        top = np.concatenate([top, strip], axis=1)
    return top
