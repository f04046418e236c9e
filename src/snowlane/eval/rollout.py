"""One policy loop for any env with the LaneKeeping info contract (twin or car)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass
class EpisodeLog:
    """Per-step arrays of one episode."""

    lateral_error_m: list[float] = field(default_factory=list)
    heading_error_rad: list[float] = field(default_factory=list)
    speed_mps: list[float] = field(default_factory=list)
    steering: list[float] = field(default_factory=list)
    throttle: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    event: str | None = None
    lane_width_m: float = 0.0
    progress_m: float = 0.0
    route_length_m: float = 0.0
    last_info: dict = field(default_factory=dict)
    """The env's info of the final step."""

    @property
    def steps(self) -> int:
        return len(self.reward)


def run_episode(env, policy: Callable[[object], np.ndarray], seed: int | None = None,
                max_steps: int | None = None, recorder=None) -> EpisodeLog:
    """Roll out ``policy`` (observation -> action) for one episode and log what the metrics need.

    ``recorder`` (an
    :class:`snowlane.logs.recording.RolloutRecorder`) writes the MCAP dataset and/or the ``.rrd``.
    """
    obs, info = env.reset(seed=seed)
    if hasattr(policy, "reset"):  # recurrent policies start every episode from a fresh state
        policy.reset()
    if recorder is not None:
        recorder.begin(env, info, seed)
    log = EpisodeLog(lane_width_m=info["lane_width_m"], route_length_m=info["route_length_m"])
    n = 0
    while max_steps is None or n < max_steps:
        action = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        if recorder is not None:
            recorder.step(env, obs, action, info, policy)
        n += 1
        log.reward.append(float(reward))
        for key in ("lateral_error_m", "heading_error_rad", "speed_mps", "steering", "throttle", "x", "y"):
            getattr(log, key).append(float(info[key]))
        if terminated or truncated:
            log.event = info["event"] or ("time-limit" if truncated else None)
            break
    log.progress_m = float(info["progress_m"])
    log.last_info = info
    if recorder is not None:  # (a caller's step cap is no event of the episode, but the recording says why it ended)
        recorder.end(env, info, log.event or ("max-steps" if max_steps is not None and n >= max_steps else None))
    return log
