"""The lane-keeping observation both sides must agree on: names, order, bounds and the builder.

The twin's env (``sim/env.py``), the car stack (``real/stack.py``), the policy loader, the
recordings and the transfer datasets all build or read these vectors through this module, so
a change here is a change everywhere (and a new env version, see ``sim/env.py``).

* **State** ``[d, phi, v, c0, c1, c2, c3]`` (``STATE_NAMES``): lateral offset from the lane
  centreline (m, + left), heading error (rad, + rotated left), forward speed (m/s) and the
  vehicle-frame centreline cubic ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3``.
* **Kinematics** ``[v, d, phi]`` (``KINEMATICS_NAMES``): AR-CADPG's vector beside the image,
  in the paper's order.
* **Action history** (a policy's option, ``AgentConfig.action_history``): the policy's last N commands in
  agent units ([-1, 1]), newest first, appended to the state vector or to the kinematics
  (:class:`ActionHistory`); the env never sends it, the policy keeps it.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

STATE_NAMES = ("d", "phi", "v", "c0", "c1", "c2", "c3")
"""Order of the state vector."""
KINEMATICS_NAMES = ("v", "d", "phi")
"""Order of the kinematics vector (the paper's [v_t, d_t, phi_t])."""
STATE_DIM = len(STATE_NAMES)

STATE_LOW = np.array([-1.0, -math.pi, -2.0, -2.0, -10.0, -20.0, -50.0], np.float32)
"""Lower bounds of the state vector (observations are clipped into them)."""
STATE_HIGH = np.array([1.0, math.pi, 6.0, 2.0, 10.0, 20.0, 50.0], np.float32)
"""Upper bounds of the state vector."""

KINEMATICS_INDEX = np.array([STATE_NAMES.index(n) for n in KINEMATICS_NAMES])
"""Where each kinematics entry sits in the state vector."""
KINEMATICS_LOW, KINEMATICS_HIGH = STATE_LOW[KINEMATICS_INDEX], STATE_HIGH[KINEMATICS_INDEX]

OBSERVATION_MODES = ("state", "image", "perceived")
"""'state': the state vector from the twin's truth; 'perceived': the same vector from the camera;
'image': a Dict of the camera image and the kinematics vector."""
IMAGE_KEY, KINEMATICS_KEY = "image", "kinematics"

ROAD_AHEAD_KEY = "road_ahead"
"""Info key of the twin's image observations: what the frame shows of the road, ``ROAD_AHEAD_NAMES``, from the
twin's truth. A training target for an image encoder's auxiliary head (``AgentConfig.aux_road``), never an input:
a car has no such thing."""
ROAD_AHEAD_STATIONS_M = (0.0, 0.375, 0.75, 1.125, 1.5)
"""Distances ahead (m, over the centreline fit's look-ahead) at which the road's lateral offset is a target."""
ROAD_AHEAD_NAMES = tuple(f"y{x:g}" for x in ROAD_AHEAD_STATIONS_M) + ("curvature_ahead",)
"""The centreline's lateral offset (m, + left) at each station, then the signed largest curvature within the
look-ahead (1/m): the centreline cubic c0..c3 as offsets, which stay on one scale where the cubic's coefficients
do not (c3 spreads 100x wider on curves than on the straights a warm-up sees)."""
ROAD_AHEAD_SCALE = np.array([0.05] * len(ROAD_AHEAD_STATIONS_M) + [1.0], np.float32)
"""The unit of each target in the head's loss: 5 cm of offset (the twin's lanes are 0.4 m wide), 1 per metre."""
ROAD_AHEAD_LIMIT = np.array([1.0] * len(ROAD_AHEAD_STATIONS_M) + [10.0], np.float32)
"""Targets are clipped to +- this (a route's end, a junction's tightest turn)."""


def state_vector(d: float, phi: float, v: float, coefficients) -> np.ndarray:
    """The clipped float32 state vector ``[d, phi, v, c0..c3]``."""
    obs = np.empty(STATE_DIM, np.float32)
    obs[0], obs[1], obs[2] = d, phi, v
    obs[3:] = coefficients
    return np.minimum(np.maximum(obs, STATE_LOW, out=obs), STATE_HIGH, out=obs)


def road_ahead(coefficients, curvature_ahead: float) -> np.ndarray:
    """The clipped float32 ``ROAD_AHEAD_NAMES`` vector from the centreline cubic and the curvature ahead."""
    c0, c1, c2, c3 = (float(c) for c in coefficients)
    x = np.asarray(ROAD_AHEAD_STATIONS_M, np.float64)
    out = np.append(c0 + x * (c1 + x * (c2 + x * c3)), curvature_ahead).astype(np.float32)
    return np.clip(out, -ROAD_AHEAD_LIMIT, ROAD_AHEAD_LIMIT)


def kinematics(state: np.ndarray) -> np.ndarray:
    """The kinematics vector ``[v, d, phi]`` of a state vector (bounds already hold)."""
    return np.asarray(state, np.float32)[KINEMATICS_INDEX]


def image_observation(image: np.ndarray, state: np.ndarray) -> dict:
    """AR-CADPG's Dict observation from a camera frame and a state vector."""
    return {IMAGE_KEY: image, KINEMATICS_KEY: kinematics(state)}


def state_space() -> spaces.Box:
    return spaces.Box(STATE_LOW, STATE_HIGH, dtype=np.float32)


def image_space(height: int, width: int) -> spaces.Dict:
    return spaces.Dict({IMAGE_KEY: spaces.Box(0, 255, (height, width, 3), np.uint8),
                        KINEMATICS_KEY: spaces.Box(KINEMATICS_LOW, KINEMATICS_HIGH, dtype=np.float32)})


def observation_space(mode: str, height: int = 64, width: int | None = None) -> spaces.Space:
    """The space of an observation mode ('perceived' has the state's space)."""
    if mode in ("state", "perceived"):
        return state_space()
    if mode == "image":
        return image_space(height, width or height)
    raise ValueError(f"unknown observation mode {mode!r}: one of {OBSERVATION_MODES}")


def action_history_space(space: spaces.Space, steps: int, action_dim: int) -> spaces.Space:
    """``space`` with ``steps`` past actions (agent units, [-1, 1]) appended to its vector: a Box observation
    gets them at its end, the image observation at the end of its kinematics vector."""
    def extended(box: spaces.Box) -> spaces.Box:
        if len(box.shape) != 1:
            raise ValueError(f"an action history extends a 1-D vector observation, not one of shape {box.shape}")
        n = steps * action_dim
        return spaces.Box(np.concatenate([box.low, -np.ones(n, box.dtype)]),
                              np.concatenate([box.high, np.ones(n, box.dtype)]), dtype=box.dtype)
    if isinstance(space, spaces.Box):
        return extended(space)
    if isinstance(space, spaces.Dict) and KINEMATICS_KEY in space.spaces:
        return spaces.Dict({**space.spaces, KINEMATICS_KEY: extended(space[KINEMATICS_KEY])})
    raise ValueError(f"an action history needs a vector observation or a 'kinematics' vector, not {space}")


def with_action_history(obs, history: np.ndarray):
    """The observation with the flat history (newest action first) appended, as :func:`action_history_space`
    lays it out. The env's wrapper in training and the policy when it drives both build it here."""
    if isinstance(obs, dict):
        return {**obs, KINEMATICS_KEY: np.concatenate([np.asarray(obs[KINEMATICS_KEY], np.float32), history])}
    return np.concatenate([np.asarray(obs, np.float32).ravel(), history])


def agent_units(action, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Commands in the env's units (bounds ``low``, ``high``) -> an agent's [-1, 1], clipped (any leading shape)."""
    return np.clip(2.0 * (np.asarray(action, np.float32) - low) / (high - low) - 1.0, -1.0, 1.0)


class ActionHistory:
    """The last ``steps`` commands (agent units: the action space mapped to [-1, 1]), newest first, for a
    policy to read beside its observation. Under a dead time and actuator lags the observation alone does not
    say what the car will do next: the commands still on their way do (the augmented state of a delayed MDP,
    Katsikopoulos & Engelbrecht 2003)."""

    def __init__(self, steps: int, action_space: spaces.Box):
        if steps < 1:
            raise ValueError(f"an action history needs at least one step, got {steps}")
        self.low = np.asarray(action_space.low, np.float32)
        self.high = np.asarray(action_space.high, np.float32)
        self.steps, self.dim = steps, int(action_space.shape[0])
        self.values = np.zeros(steps * self.dim, np.float32)

    def reset(self) -> None:
        self.values[:] = 0.0

    def push(self, env_action) -> None:
        """Record a command in the env's units."""
        self.values[self.dim:] = self.values[:-self.dim]
        self.replace(env_action)

    def replace(self, env_action) -> None:
        """Make the newest entry ``env_action``: what was sent instead of what the policy asked for (the car's
        speed limit, rate limiter or an identification signal changed it)."""
        self.values[: self.dim] = agent_units(env_action, self.low, self.high)

    def observe(self, obs):
        return with_action_history(obs, self.values.copy())

