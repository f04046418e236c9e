"""A car's perception error as a model the twin plays (fitted by :mod:`snowlane.transfer.perception_error`).

The model, in the sense of Piazzoni et al. (2020, "Modeling perception errors towards robust decision
making in autonomous vehicles"): the error of the perceived centreline at ``OFFSETS_X`` (0, 1/3, 2/3,
1 m ahead; four points fix a cubic) is

    e_t = mu + G y_t + r_t,        r_t = rho r_{t-1} + sqrt(1 - rho^2) w_t,   w_t ~ N(0, S)

with ``y_t`` the true positions at the same points: a bias ``mu``, a gain error ``G`` (a perception
that reads an off-centre car as more centred than it is has G < 0 on the diagonal) and coloured
noise of stationary covariance ``S`` and per-frame correlation ``rho``.

**Playing it** (:class:`ModelledPerception`): a wrapper on a twin env that observes the truth
(``observation='state'``, or AR-CADPG's image with true kinematics) turns the true centreline into
what the car's perception would report: positions at ``OFFSETS_X`` plus the modelled error, refitted
to c0..c3, and d, phi moved by what that does to them (``pose_from_coefficients``). Inside junctions
the car steers on the map (no error), as the car stack does. Each episode's noise draws from a
generator seeded by the episode's seed, so runs repeat. ``eval --inputs modelled`` and ``fine-tune
--inputs modelled`` use it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from snowlane.contract import observation as obs_contract
from snowlane.perception.centerline import pose_from_coefficients

OFFSETS_X = np.array([0.0, 1 / 3, 2 / 3, 1.0])
"""Distances ahead (m) where errors are measured and modelled (four points: one cubic)."""
_V = OFFSETS_X[None, :] ** np.arange(4)[:, None]
"""coefficients (N, 4) @ _V -> positions at OFFSETS_X (N, 4)."""
_V_INV = np.linalg.inv(_V)
SCHEMA = 1
NOISE_SEED = 0x5E7E
"""Mixed into each episode's seed for the error draws (so they never repeat the twin's own draws)."""


@dataclass(frozen=True)
class PerceptionErrorModel:
    """Bias, gain error and coloured noise of a car's perceived centreline (see the module doc)."""

    mean_m: tuple[float, ...]
    """mu: the mean error at OFFSETS_X (m)."""
    gain: tuple[tuple[float, ...], ...]
    """G (4x4): error = ... + G @ true positions (row: the error's point, column: the truth's point)."""
    cov_m2: tuple[tuple[float, ...], ...]
    """S (4x4): stationary covariance of the remaining error (m^2)."""
    rho: float
    """Correlation of the remaining error from one frame to the next."""
    frames: int = 0
    """Labelled frames the fit used."""
    pairs: int = 0
    """Consecutive labelled pairs behind rho."""
    frame_dt_s: float = 1 / 30
    """The frame period rho refers to."""
    source: str = ""
    """What it was fitted on (weights, calibration, recordings)."""

    def validate(self) -> None:
        mu, g, s = np.asarray(self.mean_m, float), np.asarray(self.gain, float), np.asarray(self.cov_m2, float)
        if mu.shape != (4,) or g.shape != (4, 4) or s.shape != (4, 4):
            raise ValueError(f"a perception error model needs mean_m (4), gain (4x4) and cov_m2 (4x4); got shapes "
                             f"{mu.shape}, {g.shape}, {s.shape}")
        if not (np.isfinite(mu).all() and np.isfinite(g).all() and np.isfinite(s).all()):
            raise ValueError("a perception error model's mean_m, gain and cov_m2 must be finite")
        if not np.allclose(s, s.T, atol=1e-9) or np.linalg.eigvalsh(s).min() < -1e-9:
            raise ValueError("perception error model: cov_m2 must be a symmetric positive semi-definite matrix")
        if not (math.isfinite(self.rho) and 0.0 <= self.rho < 1.0):
            raise ValueError(f"perception error model: rho must be in [0, 1), got {self.rho}")
        if not (math.isfinite(self.frame_dt_s) and self.frame_dt_s > 0):
            raise ValueError(f"perception error model: frame_dt_s must be positive, got {self.frame_dt_s}")

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"schema": SCHEMA, **asdict(self)}, indent=1))

    @staticmethod
    def load(path: str | Path) -> PerceptionErrorModel:
        p = Path(path)
        try:
            raw = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read the perception error model {p}: {e}") from None
        if not isinstance(raw, dict) or raw.get("schema") != SCHEMA:
            raise ValueError(f"{p} is not a perception error model (schema {SCHEMA}) from 'snowlane fine-tune perception'")
        fields = set(PerceptionErrorModel.__dataclass_fields__)
        unknown = set(raw) - fields - {"schema"}
        if unknown:
            raise ValueError(f"{p}: unknown perception error model field(s) {sorted(unknown)}")
        try:
            model = PerceptionErrorModel(**{k: v for k, v in raw.items() if k in fields})
            model.validate()
        except (TypeError, ValueError) as e:
            raise ValueError(f"{p}: {e}") from None
        return model

    # ------------------------------------------------------------------ use
    def stationary_rms_m(self) -> list[float]:
        """RMS of the noise part at each point (m)."""
        return np.sqrt(np.diag(np.asarray(self.cov_m2))).tolist()

    def process(self, seed: int) -> ErrorProcess:
        return ErrorProcess(self, seed)


class ErrorProcess:
    """One episode's error draws: ``perturb(coefficients) -> coefficients`` as perceived, one call per frame."""

    def __init__(self, model: PerceptionErrorModel, seed: int):
        self.mu, self.g = np.asarray(model.mean_m, float), np.asarray(model.gain, float)
        s = np.asarray(model.cov_m2, float)
        w, v = np.linalg.eigh(s)
        self.root = v * np.sqrt(np.clip(w, 0.0, None))  # root @ root.T == S (also for a singular S)
        self.rho = float(model.rho)
        self.rng = np.random.default_rng([NOISE_SEED, int(seed) & 0xFFFFFFFF])
        self.r = self.root @ self.rng.standard_normal(4)

    def perturb(self, coefficients: np.ndarray) -> np.ndarray:
        y = np.asarray(coefficients, float) @ _V
        out = (y + self.mu + self.g @ y + self.r) @ _V_INV
        self.r = self.rho * self.r + math.sqrt(1.0 - self.rho ** 2) * (self.root @ self.rng.standard_normal(4))
        return out


# ---------------------------------------------------------------------------- playing it in the twin
class ModelledPerception(gym.Wrapper):
    """A twin env observing the truth -> the inputs this car's perception would give (see the module doc)."""

    def __init__(self, env: gym.Env, model: PerceptionErrorModel):
        super().__init__(env)
        model.validate()
        self.model = model
        self.process: ErrorProcess | None = None
        base = env.unwrapped
        if base.config.observation not in ("state", "image") or getattr(base, "pipeline", None) is not None:
            raise ValueError("ModelledPerception needs a twin that observes the truth (observation 'state', or 'image' "
                             "without a perception pipeline): it stands in for the perception")

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.process = self.model.process(0 if seed is None else seed)
        return self._perceive(obs, info), info

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        return self._perceive(obs, info), reward, term, trunc, info

    def _perceive(self, obs, info: dict):
        base = self.env.unwrapped
        c_true = base.coefficients()
        c = self.process.perturb(c_true)  # drawn every frame, junction or not, so the draws do not depend on the route
        if base.config.map_in_junctions and base._in_junction():
            c = c_true
        d0, p0 = pose_from_coefficients(c_true)
        d1, p1 = pose_from_coefficients(c)
        info["perceived_lateral_m"] = float(info["lateral_error_m"] + d1 - d0)
        info["perceived_heading_rad"] = float(info["heading_error_rad"] + p1 - p0)
        if isinstance(obs, dict):
            k = np.asarray(obs[obs_contract.KINEMATICS_KEY], np.float32).copy()
            k[1], k[2] = info["perceived_lateral_m"], info["perceived_heading_rad"]
            lo, hi = obs_contract.KINEMATICS_LOW, obs_contract.KINEMATICS_HIGH
            return {**obs, obs_contract.KINEMATICS_KEY: np.clip(k, lo, hi).astype(np.float32)}
        return obs_contract.state_vector(info["perceived_lateral_m"], info["perceived_heading_rad"], float(obs[2]), c)
