"""``snowlane reality frame``: the same pose seen by the twin's camera and by a reality profile's."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.reality import load_profile


@dataclass(frozen=True)
class RealityFrameConfig:
    """Arguments of ``snowlane reality frame``."""

    profile: str = "jetracer-tatami"
    """Profile name ('twin', 'jetracer-tatami', 'random:<seed>') or file."""
    out: str = "runs/reality_frame.png"
    """Output PNG."""
    town: str = "alder"
    """Town the pose is on."""
    seed: int = 3
    """Episode seed (route and start)."""
    steps: int = 45
    """Steps driven straight at a moderate throttle before the picture (the same pose for both)."""
    snow: str = "none"
    """Snow level of both frames ('none' shows the camera and the track best)."""
    size: int = 224
    """Frame side (px)."""


def draw_reality_frame(cfg: RealityFrameConfig) -> str:
    profile = load_profile(cfg.profile)
    frames = []
    for reality in ("", profile):
        env = LaneKeepingEnv(observation="state", town=cfg.town, snow=cfg.snow, width=cfg.size, height=cfg.size,
                             reality=reality, start_noise=False)
        env.reset(seed=cfg.seed)
        for _ in range(cfg.steps):
            env.step(np.array([0.0, 0.3], np.float32))
        pose = (env.state.x, env.state.y, env.state.yaw)
        frames.append((env, pose))
    # both frames from the twin's pose (the bodies differ, so their drives drift apart)
    (twin_env, pose), (real_env, _) = frames
    twin_env.place(*pose)
    real_env.place(*pose)
    a = twin_env.camera_image(snowy=cfg.snow != "none")
    b = real_env.camera_image(snowy=cfg.snow != "none")
    pad = np.full((cfg.size, 8, 3), 255, np.uint8)
    img = np.hstack([a, pad, b])
    bar = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, "twin", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, profile.name, (cfg.size + 14, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    img = np.vstack([bar, img])
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    for env, _ in frames:
        env.close()
    return str(out)
