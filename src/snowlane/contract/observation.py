"""The lane-keeping observation both sides must agree on: names, order, bounds and the builder.

The twin's env (``sim/env.py``), the car stack (``real/stack.py``), the policy loader, the
recordings and the transfer datasets all build or read these vectors through this module, so
a change here is a change everywhere (and a new env version, see ``sim/env.py``).

* **State** ``[d, phi, v, c0, c1, c2, c3]`` (``STATE_NAMES``): lateral offset from the lane
  centreline (m, + left), heading error (rad, + rotated left), forward speed (m/s) and the
  vehicle-frame centreline cubic ``y(x) = c0 + c1 x + c2 x^2 + c3 x^3``.
* **Kinematics** ``[v, d, phi]`` (``KINEMATICS_NAMES``): AR-CADPG's vector beside the image,
  in the paper's order.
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


def state_vector(d: float, phi: float, v: float, coefficients) -> np.ndarray:
    """The clipped float32 state vector ``[d, phi, v, c0..c3]``."""
    obs = np.empty(STATE_DIM, np.float32)
    obs[0], obs[1], obs[2] = d, phi, v
    obs[3:] = coefficients
    return np.minimum(np.maximum(obs, STATE_LOW, out=obs), STATE_HIGH, out=obs)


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
