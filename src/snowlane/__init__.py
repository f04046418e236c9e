"""snowlane: robust RL lane keeping on snowy roads, from a PyBullet twin to a JetRacer."""

__version__ = "0.1.0"

from snowlane.sim import register_envs as _register_envs

_register_envs()
