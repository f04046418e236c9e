"""The digital twin: towns, routes, the car in PyBullet, camera, snow and the Gymnasium env."""

import gymnasium


def register_envs() -> None:
    """Register ``snowlane/LaneKeeping-v0`` with Gymnasium (idempotent)."""
    if "snowlane/LaneKeeping-v0" not in gymnasium.registry:
        gymnasium.register(id="snowlane/LaneKeeping-v0", entry_point="snowlane.sim.env:LaneKeepingEnv",
                           max_episode_steps=None)
