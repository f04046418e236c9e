"""System identification: from recorded commands, T265 samples and camera stamps to a calibrated twin.

``snowlane identify DIR --out calibrated.json`` estimates what the car's own data can tell, each
with a 95 % confidence interval and the minutes it used, and writes a reality profile (the schema
of ``snowlane reality show --json``): the twin with the identified values in the fields of the
same name; the fields it cannot identify keep the twin's values and are listed.

* **Steering** (curvature against the command): actuator dead time, servo lag, servo rate,
  linkage backlash, trim offset, road-wheel gain (``max_steer_rad``) and its left/right asymmetry.
  A grey-box model (command held between stamps -> dead time -> rate limit -> first-order lag ->
  backlash -> offset -> gain -> yaw rate = v tan(delta) / L) is fitted to the T265 yaw rate by
  output error (``scipy.optimize.least_squares``) over 3-s windows (multiple shooting, so a
  window's error never carries into the next), started from a dead time found by
  cross-correlating the command's steps with the yaw rate's (``scipy.signal.correlate``).
* **Drive** (speed against the throttle): ESC lag, dead band, motor free speed, stall force,
  rolling resistance and battery sag, by the same output-error fit of the T265 speed over 2-s
  windows, each started from the measured speed.
* **Camera**: frame rate, capture jitter and dropped frames from the frame stamps; capture
  latency by cross-correlating the heading the car perceived in each frame with the T265 yaw.
* **T265**: rate, output latency (arrival minus device stamp), white noise and random-walk drift
  (from 200-Hz differences at several lags), confidence drops and gaps.

Every model fit runs twice: on the recording, and on the same commands replayed open-loop in the
stock twin, whose values are known. The stock fit calibrates what the grey-box model does not
capture (PyBullet's tyres, the physics step): an identified value is reported relative to the
stock one (dead time minus the stock fit's, gains scaled by stock true over stock fit). Then the dead time
and the lags are bias-corrected by indirect inference (``bias_steps``, :func:`_correct_bias`): the commands
are replayed in the twin calibrated so far, the same fits run on that replay, and each estimate moves by what
the fits got wrong there, where the value is known.

Only what the car recorded is read (:mod:`snowlane.transfer.dataset`); the twin used for the
stock replay and the fidelity check is the training twin, never the reality the data came from.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import optimize, signal

from snowlane.sim.car import CarParams
from snowlane.sim.emulated import ActuatorEmulator
from snowlane.sim.reality import TWIN, RealityProfile, car_params, profile_from_dict
from snowlane.sim.world import PhysicsConfig, World
from snowlane.transfer.dataset import Drive, first_minutes, load

GRID_HZ = 180.0
"""Rate of the grey-box models (s^-1): fine against the 30-Hz commands and the 90-Hz twin physics."""
WHEELBASE_M = CarParams().wheelbase_m
"""The car's wheelbase (a ruler measures it; the model needs it to turn curvature into road-wheel angle)."""
STOCK_MU = 0.5
"""Friction of the stock and calibrated replays (the twin's validation friction; not identifiable here)."""
Z95 = 1.96


@dataclass(frozen=True)
class IdentifyConfig:
    """Arguments of ``snowlane identify``."""

    out: str = "calibrated.json"
    """The calibrated reality profile (the report goes beside it, as <name>.report.json)."""
    holdout: float = 0.2
    """Fraction of the data (the last part of each recording's driving) kept out of the fits for the fidelity check."""
    camera_minutes: float = 2.0
    """Minutes of frames run through perception for the camera latency (0: skip it)."""
    min_speed_mps: float = 0.3
    """Steering is fitted where the car moves at least this fast."""
    figure: str = ""
    """Also draw the fidelity check (measured vs stock vs calibrated) to this PNG (default: beside --out)."""
    rrd: str = ""
    """Also write the fidelity traces as a rerun recording (default: beside --out)."""
    car_id: str = ""
    """Only recordings of this car (default: the first recording's)."""
    minutes: float = 0.0
    """Use only the first this many minutes of each recording (0: all of it)."""
    bias_steps: int = 1
    """Bias-correction steps for the dead time and the lags (indirect inference): replay the recorded commands in
    the twin calibrated so far, fit the same models to that replay, and move each estimate by what the fit got
    wrong there (0: the fits' values as they are)."""

    def validate(self) -> None:
        if not 0 <= self.bias_steps <= 5:
            raise ValueError(f"bias_steps must be in [0, 5], got {self.bias_steps}")
        if self.minutes < 0:
            raise ValueError(f"minutes must be >= 0 (0: all), got {self.minutes}")
        if not 0 <= self.holdout < 0.9:
            raise ValueError(f"holdout must be in [0, 0.9), got {self.holdout}")
        if self.camera_minutes < 0 or self.min_speed_mps < 0:
            raise ValueError("camera_minutes and min_speed_mps must be >= 0")


@dataclass
class Estimate:
    """One identified value: the profile field it fills, a 95 % interval, the minutes of data it used."""

    field: str
    value: float
    low: float
    high: float
    minutes: float
    method: str

    def to_dict(self) -> dict:
        return {"field": self.field, "value": self.value, "ci95": [self.low, self.high], "minutes": round(self.minutes, 2),
                "method": self.method}


@dataclass
class Identification:
    estimates: dict[str, Estimate]
    profile: RealityProfile
    not_identified: dict[str, str]
    """Fields kept at the twin's value, with why (not identifiable from these data, too little excitation)."""
    minutes: float
    fit_minutes: float
    fidelity: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    traces: dict = field(default_factory=dict, repr=False)
    best_guesses: dict = field(default_factory=dict)
    """Fields the data estimate too loosely to calibrate (the profile keeps the twin's value), but which matter in
    closed loop: ``{field: {"value", "range": [low, high], "why"}}``. ``snowlane fine-tune`` drives its twin at
    the value and randomises its episodes over the range (identify what can be, randomise what cannot)."""

    def to_dict(self) -> dict:
        return {"minutes": round(self.minutes, 2), "fit_minutes": round(self.fit_minutes, 2),
                "estimates": {k: e.to_dict() for k, e in self.estimates.items()},
                "not_identified": self.not_identified, "best_guesses": self.best_guesses, "fidelity": self.fidelity,
                "warnings": self.warnings, "profile": self.profile.to_dict()}


# ---------------------------------------------------------------------------- windows of data
@dataclass
class _Window:
    drive: Drive
    t0: float
    """First modelled instant (the warm-up starts here); samples count from ``t0 + warm``."""
    t_meas: np.ndarray
    """T265 stamps compared with the model."""
    y_meas: np.ndarray
    speed_grid: np.ndarray
    """Measured forward speed on the model grid."""


def _speed(t265: np.ndarray) -> np.ndarray:
    return t265[:, 5] * np.cos(t265[:, 4]) + t265[:, 6] * np.sin(t265[:, 4])


def _windows(drives, spans, length: float, warm: float, channel: str, min_speed: float) -> list[_Window]:
    """Windows of ``length`` s (after ``warm`` s of warm-up) inside each drive's fitting span."""
    h = 1.0 / GRID_HZ
    n = int(round((length + warm) / h))
    out = []
    for d, (lo, hi) in zip(drives, spans):
        tr = d.t265
        if len(tr) < 10:
            continue
        ok = tr[:, 8] >= 3  # confident samples only
        v = _speed(tr)
        start = max(lo, d.cmd_stamp[0]) + 0.0
        while start + warm + length <= min(hi, d.cmd_stamp[-1]):
            a, b = start + warm, start + warm + length
            sel = ok & (tr[:, 0] >= a) & (tr[:, 0] < b)
            if channel == "steer":
                sel &= (v > min_speed) & (np.abs(tr[:, 7] * v) < 1.5)  # well below the tyres' grip
            if sel.sum() >= 0.5 * length * 100:
                grid = start + h * np.arange(1, n + 1)
                y = tr[sel, 7] if channel == "steer" else v[sel]
                out.append(_Window(d, start, tr[sel, 0], y, np.interp(grid, tr[:, 0], v)))
            start += length
    return out


def _zoh(d: Drive, column: int) -> tuple[np.ndarray, np.ndarray]:
    """Knots and running integral of a command held from each stamp to the next."""
    knots = np.append(d.cmd_stamp, d.cmd_stamp[-1] + d.period_s)
    vals = d.action[:, column].astype(float)
    return knots, np.concatenate([[0.0], np.cumsum(vals * np.diff(knots))])


def _delayed(windows: list[_Window], column: int, delay: float) -> np.ndarray:
    """(W, K) the command averaged over each grid cell, ``delay`` s late (continuous in the delay); the windows of
    one drive in one interpolation."""
    h = 1.0 / GRID_HZ
    steps = h * np.arange(1, len(windows[0].speed_grid) + 1)
    out = np.empty((len(windows), len(steps)))
    by_drive: dict[int, list[int]] = {}
    for i, w in enumerate(windows):
        by_drive.setdefault(id(w.drive), []).append(i)
    for rows in by_drive.values():
        drive = windows[rows[0]].drive
        knots, integral = _zoh(drive, column)
        t = np.array([windows[i].t0 for i in rows])[:, None] + steps - delay
        first = drive.action[0, column]  # before the first stamp, the first command (not zero)
        hi = np.interp(t, knots, integral) + np.minimum(t - knots[0], 0) * first
        lo = np.interp(t - h, knots, integral) + np.minimum(t - h - knots[0], 0) * first
        out[rows] = (hi - lo) / h
    return out


def _sampler(windows: list[_Window], k: int):
    """``model (W, K) -> values at each window's measurement stamps, concatenated``: np.interp's linear
    interpolation on each window's grid, its weights worked out once for a fit's thousands of calls."""
    h = 1.0 / GRID_HZ
    index, frac = [], []
    for j, w in enumerate(windows):
        grid = w.t0 + h * np.arange(1, k + 1)
        x = np.clip(w.t_meas, grid[0], grid[-1])
        i = np.clip(np.searchsorted(grid, x, side="right") - 1, 0, k - 2)
        index.append(j * k + i)
        frac.append((x - grid[i]) / (grid[i + 1] - grid[i]))
    index, frac = np.concatenate(index), np.concatenate(frac)

    def sample(model: np.ndarray) -> np.ndarray:
        """(W, K) -> (n,); a batch (B, W, K) -> (B, n)."""
        flat = model.reshape(model.shape[:-2] + (-1,))
        lo = flat[..., index]
        return lo + (flat[..., index + 1] - lo) * frac
    return sample


# ---------------------------------------------------------------------------- steering model
STEER_PARAMS = ("dead_time_s", "servo_tau_s", "servo_rate", "servo_backlash", "steering_offset", "max_steer_rad",
                "steer_asymmetry")
STEER_BOUNDS = ([0.0, 0.0, 1.0, 0.0, -0.2, 0.1, -0.4], [0.3, 0.3, 40.0, 0.1, 0.2, 0.9, 0.4])
NO_LIMIT = 1e3
"""A servo rate (units/s) that never limits."""
RATE_GUESS_BELOW = 30.0
"""A fitted servo rate (units/s) below this is a limit the data show (the fit's bound is 40: no limit seen)."""
RATE_GUESS_FACTOR = 2.0
"""A best-guessed servo rate is randomised over [fit / factor, fit * factor] by fine-tuning."""


def params(*fields) -> np.ndarray:
    """A model's parameter vector from scalars and rows: (k,) for one set, (k, B) for a batch of B sets (what a
    fit's finite differences evaluate at once, :func:`_objective`)."""
    return np.array(np.broadcast_arrays(*[np.asarray(f, dtype=float) for f in fields]))


def _per_set(x) -> np.ndarray:
    """A parameter (a scalar or one value per set) as a (B, 1) column against a (B, W) state."""
    return np.asarray(x, dtype=float).reshape(-1, 1)


def _lag_factor(tau, h: float) -> np.ndarray:
    """exp(-h / tau) per set, 0 where there is no lag."""
    return np.array([math.exp(-h / t) if t > 1e-4 else 0.0 for t in np.atleast_1d(np.asarray(tau, dtype=float))])


def _commands(windows: list[_Window], column: int, delay) -> np.ndarray:
    """(B, W, K) :func:`_delayed` for each set's delay."""
    return np.stack([_delayed(windows, column, float(d)) for d in np.atleast_1d(delay)])


def _batched(p: np.ndarray, out: np.ndarray) -> np.ndarray:
    """A model's (B, W, K) output as the caller asked: (W, K) for one parameter vector."""
    return out[0] if np.ndim(p) == 1 else out


def steer_model(windows: list[_Window], p: np.ndarray, post: tuple | None = None) -> np.ndarray:
    """Yaw rate (W, K) the grey-box steering model gives for parameters ``p`` (see STEER_PARAMS); for a batch of
    sets ``p`` (7, B) (:func:`params`), (B, W, K). ``post``: the stock twin's own dead time, lag and road-wheel slew
    (rad/s) after the gain (its fit on the stock replay; scalars or one per set)."""
    T, tau, rate, play, offset, gain, asym = p
    T0, tau0, slew0 = post or (0.0, 0.0, 0.0)
    h = 1.0 / GRID_HZ
    u = _commands(windows, 0, np.atleast_1d(T) + T0)  # (B, W, K)
    a, a0 = _per_set(_lag_factor(tau, h)), _per_set(_lag_factor(tau0, h))
    step, step0 = _per_set(rate) * h, _per_set(slew0) * h
    half, offset, gain = _per_set(play) / 2, _per_set(offset), _per_set(gain)
    right, left = 1 + 0.5 * _per_set(asym), 1 - 0.5 * _per_set(asym)
    slewing = step0 > 0
    y_rate = u[:, :, 0].copy()
    y_lag = y_rate.copy()
    y_bl = y_rate.copy()
    wheel = wheel_lag = None
    u = np.moveaxis(u, 2, 0).copy()  # (K, B, W): one slice a step (np.minimum/maximum: np.clip's wrapper costs more)
    out = np.empty_like(u)
    for k in range(len(u)):
        y_rate = y_rate + np.minimum(np.maximum(u[k] - y_rate, -step), step)
        y_lag = y_rate + (y_lag - y_rate) * a
        y_bl = np.minimum(np.maximum(y_bl, y_lag - half), y_lag + half)  # the backlash's dead zone
        s = np.minimum(np.maximum(y_bl + offset, -1.0), 1.0)
        target = s * gain * np.where(s < 0, right, left)  # JetRacer: + steers right
        if post is None:
            out[k] = target
            continue
        if wheel is None:
            wheel, wheel_lag = target.copy(), target.copy()
        wheel = np.where(slewing, wheel + np.minimum(np.maximum(target - wheel, -step0), step0), target)
        wheel_lag = wheel + (wheel_lag - wheel) * a0
        out[k] = wheel_lag
    v = np.array([w.speed_grid for w in windows])
    return _batched(p, -v * np.tan(np.moveaxis(out, 0, 2)) / WHEELBASE_M)


# ---------------------------------------------------------------------------- drive model
DRIVE_PARAMS = ("esc_tau_s", "esc_deadband", "accel_mps2", "max_speed_mps", "drag_mps2", "battery_sag_per_min")
DRIVE_BOUNDS = ([0.0, 0.0, 0.5, 0.5, -0.5, 0.0], [0.6, 0.3, 15.0, 10.0, 2.0, 0.3])
BRAKE_MPS2 = CarParams().brake_force_n / (CarParams().mass_kg + 4 * CarParams().wheel_mass_kg)
"""Deceleration per unit of negative throttle (the twin's brake over its mass; braking is rare in the data)."""


def _lag(u: np.ndarray, a: float) -> np.ndarray:
    """First-order lag along axis 1, started at rest on the first input: ``y[k] = u[k] + (y[k-1] - u[k]) a``."""
    if a == 0.0:
        return u
    y, _ = signal.lfilter([1.0 - a], [1.0, -a], u, axis=1, zi=a * u[:, :1])
    return y


def drive_model(windows: list[_Window], p: np.ndarray, dead_time: float, post: tuple | None = None) -> np.ndarray:
    """Forward speed (W, K) from each window's measured starting speed, for parameters ``p`` (DRIVE_PARAMS); for a
    batch of sets ``p`` (6, B) (:func:`params`), (B, W, K). ``post``: the stock twin's own dead time and lag (its
    fit on the stock replay; scalars or one per set). The dead band is a steep smooth step (a hard one gives the
    fit no gradient). The ESC's lags, dead band and battery sag are computed for the whole grid at once; only
    the speed, which feeds back, is stepped."""
    tau, band, accel, vmax, drag, sag = p
    T0, tau0 = post or (0.0, 0.0)
    h = 1.0 / GRID_HZ
    u = _commands(windows, 1, dead_time + np.atleast_1d(T0))
    u = np.broadcast_to(u, (max(len(u), np.size(tau)),) + u.shape[1:])
    a, a0 = _lag_factor(tau, h), _lag_factor(tau0, h)
    y0 = np.stack([_lag(_lag(u[b], a[b % len(a)]), a0[b % len(a0)]) for b in range(len(u))])  # (B, W, K)
    t_abs = np.array([w.t0 for w in windows])[:, None] + h * np.arange(u.shape[2])
    gate = 0.5 * (1 + np.tanh((np.abs(y0) - _per_set(band)[:, :, None]) / DEADBAND_EDGE))
    thr = np.moveaxis(y0 * gate * np.maximum(1 - _per_set(sag)[:, :, None] * t_abs / 60.0, 0.2), 2, 0).copy()  # (K, B, W)
    brake = BRAKE_MPS2 * thr
    reverse = thr < 0
    accel, vmax, drag = _per_set(accel), _per_set(vmax), _per_set(drag)
    v = np.broadcast_to(np.array([w.speed_grid[0] for w in windows]), thr.shape[1:]).copy()
    out = np.empty_like(thr)
    for k in range(len(thr)):
        motor = accel * np.minimum(np.maximum(thr[k] - v / vmax, -1.0), 1.0)
        braking = reverse[k] & (v > 0.05)  # negative throttle while rolling brakes (the JetRacer ESC)
        dv = np.where(braking, brake[k], motor) - drag * (v > 0.01)
        v = np.maximum(v + h * dv, 0.0)
        out[k] = v
    return _batched(p, np.moveaxis(out, 0, 2))


DEADBAND_EDGE = 0.004
"""Half-width of the model's dead-band step (throttle units)."""


# ---------------------------------------------------------------------------- fitting
def _fit(fun, x0, bounds, names, n_eff_of):
    """least_squares with a 95 % interval from the Jacobian, widened for correlated residuals (a plain squared
    loss: a robust soft_l1 was tried and did not help the dead time on the four emulated cars)."""
    x0 = np.clip(x0, np.array(bounds[0]) + 1e-6, np.array(bounds[1]) - 1e-6)
    jac = fun.jacobian(bounds, 1e-3) if isinstance(fun, Residuals) else "2-point"
    res = optimize.least_squares(fun, x0, jac=jac, bounds=bounds, x_scale="jac", diff_step=1e-3, max_nfev=200)
    r = res.fun
    n, k = len(r), len(x0)
    dof = max(n - k, 1)
    s2 = float(r @ r) / dof
    inflate = n / max(n_eff_of(r), 1.0)
    try:
        cov = np.linalg.pinv(res.jac.T @ res.jac) * s2 * inflate
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        se = np.full(k, np.inf)
    return dict(zip(names, res.x)), dict(zip(names, se)), float(np.sqrt(np.mean(r ** 2)))


def _n_eff(r: np.ndarray) -> float:
    """Effective sample count of autocorrelated residuals (1 + 2 sum of positive autocorrelations)."""
    r = r - r.mean()
    if len(r) < 10 or not np.any(r):
        return float(len(r))
    ac = signal.correlate(r, r, mode="full", method="fft")[len(r) - 1:]
    ac = ac / ac[0]
    lag = int(np.argmax(ac < 0.05)) if np.any(ac < 0.05) else len(ac)
    return len(r) / (1 + 2 * float(np.sum(ac[1:max(lag, 1)])))


def _xcorr_delay(drives, spans, column: int, target) -> float | None:
    """Dead time by cross-correlating the command's changes with the response's (parabolic refinement)."""
    h = 1.0 / GRID_HZ
    num = []
    for d, (lo, hi) in zip(drives, spans):
        tr = d.t265
        if len(tr) < 50 or hi - lo < 2:
            continue
        t = np.arange(max(lo, d.cmd_stamp[0]), min(hi, d.cmd_stamp[-1]), h)
        knots, integral = _zoh(d, column)
        u = np.diff(np.interp(t, knots, integral)) / h
        y = target(d, t[1:])
        du, dy = np.diff(u), np.diff(y)
        if np.std(du) == 0 or np.std(dy) == 0:
            continue
        num.append((du, dy))
    if not num:
        return None
    lags = np.arange(0, int(0.4 * GRID_HZ))
    total = np.zeros(len(lags))
    for du, dy in num:
        c = signal.correlate(dy, du, mode="full", method="fft")
        zero = len(du) - 1
        total += c[zero + lags]
    k = int(np.argmax(np.abs(total)))
    if 0 < k < len(lags) - 1:
        a, b, c = np.abs(total[k - 1:k + 2])
        k = k + 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c != 0 else k
    return float(k * h)


# ---------------------------------------------------------------------------- the stock replay
def replay(d: Drive, profile: RealityProfile, t0: float, t1: float, mu: float = STOCK_MU,
           state0: tuple[float, float, float] | None = None, world: World | None = None) -> np.ndarray:
    """Drive ``d``'s commands open-loop from ``t0`` to ``t1`` in the twin with ``profile``'s car and actuators:
    (n, 4) rows of time, forward speed, yaw rate and steering angle at every physics step.
    ``state0``: starting (speed, yaw rate, road-wheel angle); default the recording's speed and yaw rate."""
    physics = PhysicsConfig()
    h = physics.physics_dt_s
    own = world is None
    w = world or World(physics, car_params(CarParams(), profile.dynamics))
    try:
        w.set_car(car_params(CarParams(), profile.dynamics))
        w.restore()
        w.configure_road(profile.track.mu or mu)
        tr = d.t265
        if state0 is None:
            i = int(np.clip(np.searchsorted(tr[:, 0], t0), 0, len(tr) - 1))
            state0 = (float(_speed(tr[i:i + 1])[0]), float(tr[i, 7]), 0.0)
        w.reset_car(0.0, 0.0, 0.0, *state0)
        w.car.driven_s = max(t0, 0.0)  # the battery has sagged for the recording's time so far, as on the car
        act = ActuatorEmulator(profile.actuators, h) if not profile.actuators.neutral else None
        cmd = lambda t: d.action[int(np.clip(np.searchsorted(d.cmd_stamp, t, "right") - 1, 0, len(d) - 1))]  # noqa: E731
        if act is not None:  # the actuators' state: the commands of the last half second
            for t in np.arange(t0 - 0.5, t0, h):
                act.apply(*map(float, cmd(t)), t)
        rows = []
        w.trace = []
        t = t0
        while t < t1 - 1e-9:
            def actuate(s, t=t):
                u = cmd(t + s)
                return act.apply(float(u[0]), float(u[1]), t + s) if act is not None else (float(u[0]), float(u[1]))
            st = w.step(0.0, 0.0, actuate)
            for k, (_, s_) in enumerate(w.trace):
                rows.append((t + (k + 1) * h, s_.vx, s_.yaw_rate, s_.steer_rad))
            t += physics.control_dt_s
            rows.append((t, st.vx, st.yaw_rate, st.steer_rad))
        return np.array(rows)
    finally:
        if own:
            w.close()


def _replayed(drives: list[Drive], spans, world: World, profile: RealityProfile = TWIN) -> list[Drive]:
    """The drives as the stock twin (or ``profile``'s) answers their commands over the fitting ``spans`` (a span
    of 4 s or less: no samples)."""
    return [_replayed_drive(d, a, b, world, profile) if b - a > 4 else dataclasses.replace(d, t265=d.t265[:0])
            for d, (a, b) in zip(drives, spans)]


def _replayed_drive(d: Drive, lo: float, hi: float, world: World, profile: RealityProfile) -> Drive:
    """One drive as ``profile``'s twin answers its commands: T265-like samples (no noise) of a replay."""
    rows = replay(d, profile, lo, hi, world=world)
    n = len(rows)
    t265 = np.zeros((n, 9))
    t265[:, 0] = t265[:, 1] = rows[:, 0]
    t265[:, 5] = rows[:, 1]  # yaw 0 in column 4: the forward speed is vx
    t265[:, 7] = rows[:, 2]
    t265[:, 8] = 3
    return dataclasses.replace(d, t265=t265)


# ---------------------------------------------------------------------------- the parts
STOCK_STEER = ("dead_time_s", "lag_s", "slew_rad_s", "max_steer_rad")
STOCK_DRIVE = ("lag_s", "accel_mps2", "max_speed_mps", "drag_mps2")


def _objective(wins: list[_Window], simulate):
    """(residuals(p), scale): the model's grid output ``simulate(p)`` against the windows' measurements, scaled."""
    y = np.concatenate([w.y_meas for w in wins])
    scale = max(float(np.std(y)), 1e-3)
    sample = _sampler(wins, len(wins[0].speed_grid))
    return Residuals(lambda p: (sample(simulate(p)) - y) / scale), scale


class Residuals:
    """``residuals(p)`` of a fit, and :meth:`jacobian`: scipy's forward differences (``diff_step``, one-sided
    away from a bound, as ``least_squares(jac='2-point')`` takes them) with every perturbed set simulated in one
    batch (the models step all sets together: one Python loop over time instead of one per parameter)."""

    def __init__(self, fun):
        self.fun, self.last = fun, None

    def __call__(self, p: np.ndarray) -> np.ndarray:
        r = self.fun(p)
        self.last = (np.array(p, dtype=float), r)
        return r

    def jacobian(self, bounds, diff_step: float):
        lo, hi = (np.asarray(b, dtype=float) for b in bounds)

        def jac(x: np.ndarray) -> np.ndarray:
            sign = np.where(x >= 0, 1.0, -1.0)
            step = diff_step * sign * np.abs(x)
            step = np.where((x + step) - x == 0, np.finfo(float).eps ** 0.5 * sign * np.maximum(1.0, np.abs(x)), step)
            out = (x + step < lo) | (x + step > hi)
            fits = np.abs(step) <= np.maximum(x - lo, hi - x)
            step = np.where(out & fits, -step, step)
            toward_hi = (hi - x >= x - lo) & ~fits
            step = np.where(toward_hi, hi - x, np.where(~fits & ~toward_hi, lo - x, step))
            sets = x[:, None] + np.diag(step)  # (k, k): column j moves parameter j
            have = self.last is not None and np.array_equal(self.last[0], x)
            f = self.fun(sets if have else np.concatenate([x[:, None], sets], axis=1))
            f0, moved = (self.last[1], f) if have else (f[0], f[1:])
            return ((moved - f0) / (sets.diagonal() - x)[:, None]).T
        return jac


def _stock_steering(stock, spans, cfg):
    """The stock twin's own steering response, fitted with its actuators as they are (neutral): dead time,
    lag and road-wheel slew after the gain, and the gain the model sees."""
    wins = _windows(stock, spans, 3.0, 0.5, "steer", cfg.min_speed_mps)
    if len(wins) < 5:
        return None
    fun, _ = _objective(wins, lambda q: steer_model(wins, params(0.0, 0.0, 1e6, 0.0, 0.0, q[3], 0.0), (q[0], q[1], q[2])))

    best, _, _ = _fit(fun, np.array([0.01, 0.01, 6.0, 0.44]), ([0.0, 0.0, 0.5, 0.1], [0.1, 0.1, 30.0, 0.9]),
                      STOCK_STEER, _n_eff)
    return best


def _bias(check: dict, known: dict, fitted: dict) -> dict:
    """How far the method lands from known values on the stock replay: absolute for values known to be zero,
    relative (applied to ``fitted``) for the gains."""
    out = {}
    for k, truth in known.items():
        out[k] = abs(check[k] - truth) if truth == 0 else abs(check[k] / truth - 1) * abs(fitted[k])
    return out


def _interval(v: float, se: float, bias: float) -> tuple[float, float]:
    """A 95 % interval from the fit's standard error and the method's error on known data, together."""
    half = math.hypot(Z95 * se, bias)
    return v - half, v + half


def _stock_drive_fit(stock, spans):
    """The stock twin's own drive response (its ESC neutral): the lag after the throttle and the motor figures
    the model sees."""
    wins = _windows(stock, spans, 2.0, 0.0, "speed", 0.0)
    if len(wins) < 5:
        return None
    fun, _ = _objective(wins, lambda q: drive_model(wins, params(0.0, 0.0, q[1], q[2], q[3], 0.0), 0.0, (0.0, q[0])))

    best, _, _ = _fit(fun, np.array([0.02, 4.0, 4.0, 0.0]), ([0.0, 0.5, 0.5, -0.5], [0.3, 15.0, 10.0, 2.0]),
                      STOCK_DRIVE, _n_eff)
    return best


def _steering(drives, spans, cfg, post=None):
    """The steering fit (parameters, standard errors, RMS residual, windows), or None with too little data."""
    wins = _windows(drives, spans, 3.0, 0.5, "steer", cfg.min_speed_mps)
    if len(wins) < 5:
        return None
    yaw = lambda d, t: np.interp(t, d.t265[:, 0], d.t265[:, 7])  # noqa: E731
    T0 = _xcorr_delay(drives, spans, 0, yaw)
    T0 = 0.05 if T0 is None else max(T0 - (post[0] if post else 0.0), 0.0)
    # 1. without a rate limit: at the T265's noise a slew limit trades against the dead time (a fit with both
    #    lands the dead time 5-15 ms short on the emulated cars), so dead time and lag come from this fit
    lo, hi = STEER_BOUNDS
    free = [0, 1, 3, 4, 5, 6]  # all but the rate
    full = lambda q, rate: params(q[0], q[1], rate, q[2], q[3], q[4], q[5])  # noqa: E731
    fun, scale = _objective(wins, lambda q: steer_model(wins, full(q, NO_LIMIT), post))
    first, se1, _ = _fit(fun, np.array([T0, 0.03, 0.01, 0.0, 0.44, 0.0]), ([lo[i] for i in free], [hi[i] for i in free]),
                         tuple(STEER_PARAMS[i] for i in free), _n_eff)
    # 2. the rate limit and the rest, with the dead time and the lag held
    T, tau = first["dead_time_s"], first["servo_tau_s"]
    fun, scale = _objective(wins, lambda q: steer_model(wins, params(T, tau, *q), post))
    second, se2, rms = _fit(fun, np.array([20.0, first["servo_backlash"], first["steering_offset"], first["max_steer_rad"],
                                           first["steer_asymmetry"]]), (lo[2:], hi[2:]), STEER_PARAMS[2:], _n_eff)
    best = {"dead_time_s": T, "servo_tau_s": tau, **second}
    se = {"dead_time_s": se1["dead_time_s"], "servo_tau_s": se1["servo_tau_s"], **se2}
    return best, se, rms * scale, wins


def _drive(drives, spans, dead_time: float, post=None):
    """The drive fit (parameters, standard errors, RMS residual, windows), or None with too little data; started
    from several dead bands (the fit is local)."""
    wins = _windows(drives, spans, 2.0, 0.0, "speed", 0.0)
    if len(wins) < 5:
        return None
    fun, scale = _objective(wins, lambda p: drive_model(wins, p, dead_time, post))

    fits = [_fit(fun, np.array([0.1, band, 4.0, 4.0, 0.1, 0.0]), DRIVE_BOUNDS, DRIVE_PARAMS, _n_eff)
            for band in (0.0, 0.06, 0.12)]
    best, se, rms = min(fits, key=lambda f: f[2])
    return best, se, rms * scale, wins


def t265_stats(drives: list[Drive]) -> tuple[dict[str, tuple[float, float, float]], dict[str, str]]:
    """(value, low, high) of the T265 profile fields these samples show, and why others could not be seen."""
    out, why = {}, {}
    all_t = [d.t265 for d in drives if len(d.t265) > 20]
    if not all_t:
        return out, why
    dts = np.concatenate([np.diff(t[:, 0]) for t in all_t])
    period = float(np.median(dts))
    regular = dts[np.abs(dts - period) < 0.2 * period]
    se = float(np.std(regular) / math.sqrt(len(regular))) / period ** 2
    out["rate_hz"] = (1 / period, 1 / period - Z95 * se, 1 / period + Z95 * se)
    late = np.concatenate([t[:, 1] - t[:, 0] for t in all_t])
    v = float(np.quantile(late, 0.002))  # no sample arrives sooner than the latency
    levels = np.unique(np.round(late[late <= v + 0.02], 5))
    step = float(levels[1] - levels[0]) if len(levels) > 1 else 0.0  # arrivals come on the car's own clock ticks
    boot = _bootstrap(late, lambda x: np.quantile(x, 0.002))
    out["latency_s"] = (v, max(min(boot[0], v - step), 0.0), max(boot[1], v))
    dur = sum(float(t[-1, 0] - t[0, 0]) for t in all_t)
    out["gap_rate_hz"] = _rate(int(np.sum(dts > 2.5 * period)), dur)
    runs = []
    for t in all_t:  # confidence drops: runs of samples below 3
        low = np.concatenate([[False], t[:, 8] < 3, [False]]).astype(int)
        starts, ends = np.flatnonzero(np.diff(low) == 1), np.flatnonzero(np.diff(low) == -1)
        runs += [float(t[min(e, len(t) - 1), 0] - t[b, 0]) + period for b, e in zip(starts, ends)]
    out["confidence_drop_rate_hz"] = _rate(len(runs), dur)
    if len(runs) >= 2:
        m, s = float(np.mean(runs)), float(np.std(runs, ddof=1) / math.sqrt(len(runs)))
        out["drop_s"] = (m, max(m - Z95 * s, 0.0), m + Z95 * s)
    else:
        why["t265.drop_s"] = f"{len(runs)} confidence drop(s) in the data: too few to time"
    # white noise s and random-walk drift q per sample: var(x[i+k] - 2x[i] + x[i-k]) = 6 s^2 + 2 k q
    pos = [_noise(all_t, c, period) for c in (2, 3)]
    for name, fits, drift, per in (("position_noise_m", pos, "drift_fraction", 1 / math.sqrt(25.0)),
                                   ("yaw_noise_rad", [_noise(all_t, 4, period)], "yaw_drift_rad_per_m", 1.0),
                                   ("velocity_noise_mps", [_noise(all_t, c, period) for c in (5, 6)], None, 0),
                                   ("yaw_rate_noise", [_noise(all_t, 7, period)], None, 0)):
        fits = [f for f in fits if f is not None]
        if not fits:
            why[f"t265.{name}"] = "too few confident samples in a row"
            continue
        s2 = np.mean([f[0] for f in fits]); s2_se = np.mean([f[1] for f in fits]) / math.sqrt(len(fits))
        val = math.sqrt(max(s2, 0.0))
        out[name] = (val, math.sqrt(max(s2 - Z95 * s2_se, 0.0)), math.sqrt(max(s2 + Z95 * s2_se, 0.0)))  # a noise-free T265: ~0
        if drift:
            q = np.mean([f[2] for f in fits]); q_se = np.mean([f[3] for f in fits]) / math.sqrt(len(fits))
            ds = np.mean([f[4] for f in fits])
            if q - Z95 * q_se > 0 and ds > 0:  # the walk stands out of the noise
                out[drift] = tuple(math.sqrt(max(x, 0.0) / ds) * per for x in (q, q - Z95 * q_se, q + Z95 * q_se))
            else:
                why[f"t265.{drift}"] = "the drift is too small against the noise over these minutes (needs longer drives)"
    return out, why


def _noise(all_t, col: int, period: float):
    """(s^2, its s.e., q, its s.e., metres per sample) from second differences at lags 1-4 of one column."""
    pts = []
    dist = []
    for t in all_t:
        good = t[:, 8] >= 3
        v = np.hypot(t[:, 5], t[:, 6])
        dist.append(v[good] * period)
    for k in (1, 2, 3, 4):
        parts = []
        for t in all_t:
            x = np.unwrap(t[:, col]) if col == 4 else t[:, col]
            if len(x) <= 2 * k + 1:
                continue
            d2 = x[2 * k:] - 2 * x[k:-k] + x[:-2 * k]
            good = t[:, 8] >= 3
            ok = good[2 * k:] & good[k:-k] & good[:-2 * k]
            span = t[2 * k:, 0] - t[:-2 * k, 0]  # no gap inside the stencil
            ok &= np.abs(span - 2 * k * period) < 0.5 * period
            parts.append(d2[ok])
        d2 = np.concatenate(parts) if parts else np.zeros(0)
        if len(d2) < 200:
            return None
        mad = float(np.median(np.abs(d2 - np.median(d2))))
        var = (1.4826 * mad) ** 2
        pts.append((k, var, var * math.sqrt(2 / (0.37 * len(d2)))))  # MAD's variance is ~37 % efficient
    ks, vs, ses = (np.array(a) for a in zip(*pts))
    ses = np.maximum(ses, max(float(ses.max()) * 1e-6, 1e-30))  # exact samples: no spread at all
    (slope, icpt), cov = np.polyfit(ks, vs, 1, w=1 / ses, cov="unscaled")
    return icpt / 6.0, math.sqrt(cov[1, 1]) / 6.0, slope / 2.0, math.sqrt(cov[0, 0]) / 2.0, float(np.mean(np.concatenate(dist)))


def _rate(count: int, duration: float) -> tuple[float, float, float]:
    """A Poisson rate with its 95 % interval (normal approximation, 0 floor)."""
    if duration <= 0:
        return 0.0, 0.0, 0.0
    r = count / duration
    half = Z95 * math.sqrt(max(count, 1)) / duration
    return r, max(r - half, 0.0), r + half


def _bootstrap(x: np.ndarray, stat, n: int = 200, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    vals = [stat(x[rng.integers(0, len(x), len(x))]) for _ in range(n)]
    return float(np.quantile(vals, 0.025)), float(np.quantile(vals, 0.975))


def camera_stats(drives: list[Drive]) -> dict[str, tuple[float, float, float]]:
    out = {}
    stamps = [d.frame_stamp[d.has_frame] for d in drives if d.has_frame.sum() > 30]
    if not stamps:
        return out
    periods = np.concatenate([np.diff(s) for s in stamps])
    period = float(np.median(periods))
    missing = sum(int(np.sum(np.maximum(np.round(np.diff(s) / period) - 1, 0))) for s in stamps)
    total = sum(len(s) for s in stamps) + missing
    r, lo, hi = _rate(missing, total)
    out["drop_rate"] = (r, lo, hi)
    # jitter: residual of each stamp from a straight line through them (a half-normal delay on a grid)
    res = []
    for s in stamps:
        k = np.concatenate([[0], np.cumsum(np.round(np.diff(s) / period))])  # frame numbers, drops counted
        slope, icpt = np.polyfit(k, s, 1)
        res.append(s - (slope * k + icpt))
    res = np.concatenate(res)
    sigma = float(np.std(res) / math.sqrt(1 - 2 / math.pi))
    out["jitter_s"] = (sigma, *_bootstrap(res, lambda x: float(np.std(x) / math.sqrt(1 - 2 / math.pi))))
    out["frame_rate_hz"] = (1 / period,) * 3
    return out


def camera_latency(drives: list[Drive], spans, minutes: float, jitter_s: float):
    """(latency, low, high, minutes used) or (None, why): the lag of the heading the camera shows behind the T265
    yaw, by cross-correlating the two high-passed (the perception pipeline reads each frame's heading). Reported
    only where the correlation peak stands out: with snow and an unfamiliar surface the perceived heading can be
    too noisy to time."""
    from snowlane.perception.pipeline import PerceptionPipeline

    pipe = PerceptionPipeline(desnow=False, threads=1)
    budget = int(minutes * 60 * 30)
    pairs = []
    for d, (lo, hi) in zip(drives, spans):
        idx = [i for i in np.flatnonzero(d.has_frame) if lo <= d.frame_stamp[i] < hi][:budget]
        if len(idx) < 60 or not d.jpeg or d.jpeg[idx[0]] is None:  # (a drive the budget leaves a few frames of: none)
            continue
        budget -= len(idx)
        phi = np.array([pipe(d.frame(i)).heading_rad for i in idx])
        pairs.append((d, d.frame_stamp[idx], phi))
    if not pairs:
        return None, "no frames in the fitted part of the data"
    hp = lambda x: x - np.convolve(x, np.ones(15) / 15, "same")  # noqa: E731 - a 0.5-s high-pass
    lags = np.arange(0.0, 0.25, 0.0025)
    num, den_p, den_y = np.zeros(len(lags)), 0.0, np.zeros(len(lags))
    used = 0.0
    for d, ts, phi in pairs:
        yaw = np.unwrap(d.t265[:, 4])
        p = hp(phi)[10:-10]
        den_p += float(p @ p)
        for j, lag in enumerate(lags):
            y = hp(np.interp(ts - lag, d.t265[:, 0], yaw))[10:-10]
            num[j] += float(p @ y)
            den_y[j] += float(y @ y)
        used += (ts[-1] - ts[0]) / 60
    corr = num / np.sqrt(den_p * den_y + 1e-18)
    k = int(np.argmax(corr))
    if corr[k] < 0.3 or corr[k] - np.median(corr) < 0.1:
        return None, (f"the perceived heading does not follow the T265 yaw closely enough to time it (peak correlation "
                      f"{corr[k]:.2f}; perception needs adapting first, or measure the latency with a flashing LED in view)")
    if 0 < k < len(lags) - 1:
        a, b, c = corr[k - 1:k + 2]
        frac = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c != 0 else 0.0
    else:
        frac = 0.0
    lag = float(lags[k] + frac * (lags[1] - lags[0]))
    near = lags[corr >= corr[k] - 0.01]
    # the frame's stamp is late by the capture jitter's mean too: that part is the jitter, not the latency
    shift = jitter_s * math.sqrt(2 / math.pi)
    return (lag - shift, float(near.min()) - shift, float(near.max()) - shift, used), None


# ---------------------------------------------------------------------------- the whole
def _spans(drives: list[Drive], holdout: float) -> tuple[list, list]:
    """Per drive: the (start, end) fitted and the (start, end) held out (the last ``holdout`` of each recording)."""
    by_source: dict[str, list[Drive]] = {}
    for d in drives:
        by_source.setdefault(d.source, []).append(d)
    fit, held = [], []
    cut = {}
    for ds in by_source.values():
        total = sum(d.duration_s for d in ds)
        target, acc = (1 - holdout) * total, 0.0
        for d in ds:
            if acc + d.duration_s <= target:
                cut[id(d)] = d.cmd_stamp[-1] + 1.0
            elif acc >= target:
                cut[id(d)] = d.cmd_stamp[0] - 1.0
            else:
                cut[id(d)] = d.cmd_stamp[0] + (target - acc)
            acc += d.duration_s
    for d in drives:
        c = cut[id(d)]
        fit.append((d.cmd_stamp[0], min(c, d.cmd_stamp[-1])))
        held.append((max(c, d.cmd_stamp[0]), d.cmd_stamp[-1]))
    return fit, held


def identify(paths, cfg: IdentifyConfig = IdentifyConfig(), progress=None) -> Identification:
    """Identify what the recordings under ``paths`` show (see the module doc)."""
    cfg.validate()
    say = progress or (lambda msg: None)
    ds = load(paths, car_id=cfg.car_id or None, frames=cfg.camera_minutes > 0)
    drives = [d for d in ds.drives if len(d) >= 30]
    if cfg.minutes > 0:
        drives = first_minutes(drives, cfg.minutes)
    if not drives:
        skipped = ds.report.to_dict()["skipped"]
        raise ValueError(f"{paths}: no drive of a second or more in these recordings"
                         f"{f' (skipped: {skipped})' if skipped else ''}; 'snowlane data info' shows what they hold, "
                         f"'snowlane record' records more (give --car-id to pick one car's recordings)")
    if all(len(d.t265) < 20 for d in drives):
        raise ValueError(f"{paths}: the recordings hold no T265 samples: identification needs the odometry "
                         f"(/t265/odom). Record with the T265 running ('snowlane data info' shows what was recorded)")
    fit, held = _spans(drives, cfg.holdout)
    minutes = sum(d.duration_s for d in drives) / 60
    fit_minutes = sum(b - a for a, b in fit) / 60
    est: dict[str, Estimate] = {}
    missing: dict[str, str] = {}
    guesses: dict[str, dict] = {}
    warnings: list[str] = []
    steps = sum(int(np.sum(np.abs(np.diff(d.action[:, 0])) > 0.08)) for d in drives)
    values: dict[str, float] = {}

    def put(fld, v, lo, hi, mins, method):
        est[fld] = Estimate(fld, float(v), float(lo), float(hi), float(mins), method)
        values[fld] = float(v)

    say("T265 and camera statistics")
    stats, why = t265_stats(drives)
    missing.update(why)
    for k, (v, lo, hi) in stats.items():
        put(f"t265.{k}", v, lo, hi, minutes, "T265 stamps, arrival times and 200-Hz differences")
    cam = camera_stats(drives)
    for k in ("drop_rate", "jitter_s"):
        if k in cam:
            put(f"camera.{k}", *cam[k], minutes, "frame stamps")
    if cfg.camera_minutes > 0 and any(len(d.jpeg) and d.jpeg[0] is not None for d in drives):
        say("camera latency (perception on recorded frames)")
        got, why_not = camera_latency(drives, fit, cfg.camera_minutes, values.get("camera.jitter_s", 0.0))
        if got is not None:
            put("camera.latency_s", max(got[0], 0.0), max(got[1], 0.0), max(got[2], 0.0), got[3],
                "perceived heading against T265 yaw, cross-correlated")
        else:
            missing["camera.latency_s"] = why_not
    else:
        missing["camera.latency_s"] = "no frames were read (--camera-minutes 0, or none recorded)"

    world = World(PhysicsConfig(), car_params(CarParams(), TWIN.dynamics))
    try:
        say("stock replay of the commands (the stock twin's answers calibrate the models)")
        t_start = time.monotonic()
        stock = _replayed(drives, fit, world)
        say(f"  {time.monotonic() - t_start:.0f} s")
        say("steering fit")
        if steps < 20:
            warnings.append(f"only {steps} steering steps in the data: record with --excite for the dead time and lags")
        ref = _stock_steering(stock, fit, cfg)
        post = (ref["dead_time_s"], ref["lag_s"], ref["slew_rad_s"]) if ref is not None else None
        got = _steering(drives, fit, cfg, post) if ref is not None else None
        if got is None:
            for f in ("actuators.dead_time_s", "actuators.servo_tau_s", "actuators.steering_offset", "dynamics.max_steer_rad"):
                missing[f] = "too little driving above the minimum speed with the T265 confident: record more"
        else:
            p, se, _, wins = got
            p0 = ref
            m = len(wins) * 3.0 / 60
            # the method's own error: the same fit on the stock replay, whose actuators are known to be neutral
            check = _steering(stock, fit, cfg, post)
            bias = _bias(check[0], {"dead_time_s": 0.0, "servo_tau_s": 0.0, "steering_offset": 0.0, "servo_backlash": 0.0,
                                    "steer_asymmetry": 0.0, "max_steer_rad": p0["max_steer_rad"]}, p)
            ci = lambda k, v, s=1.0: _interval(v, se[k] * s, bias.get(k, 0.0) * s)  # noqa: E731
            how = "steering output-error fit (the stock twin's own response after it)"
            for k in ("dead_time_s", "servo_tau_s", "steering_offset", "servo_backlash"):
                put(f"actuators.{k}", p[k], *ci(k, p[k]), m, how)
            scale = TWIN.dynamics.max_steer_rad / p0["max_steer_rad"]
            put("dynamics.max_steer_rad", p["max_steer_rad"] * scale, *(x * scale for x in ci("max_steer_rad", p["max_steer_rad"])),
                m, "steering gain (curvature against the command), scaled by the stock twin's true over fitted gain")
            put("dynamics.steer_asymmetry", p["steer_asymmetry"], *ci("steer_asymmetry", p["steer_asymmetry"]), m,
                "left against right gain of the steering fit")
            missing["actuators.servo_rate"] = ("at the T265's noise a slew limit cannot be told from the dead time and "
                                               f"the lag (a fit gives {p['servo_rate']:.1f}/s, not trusted): kept")
            if p["servo_rate"] < RATE_GUESS_BELOW:  # a limit the data do show, if not where: a best guess
                rate = float(p["servo_rate"])
                guesses["actuators.servo_rate"] = {
                    "value": rate, "range": [rate / RATE_GUESS_FACTOR, rate * RATE_GUESS_FACTOR],
                    "why": "the slew limit's fit, a factor of 2 either way: a servo with no limit (the twin's) drives "
                           "a lagging car much more calmly than any real servo"}
        say("drive fit")
        dead = values.get("actuators.dead_time_s", 0.0)
        thr_std = float(np.std(np.concatenate([d.action[:, 1] for d in drives])))
        if thr_std < 0.02:
            warnings.append("the throttle hardly varied: record with --excite for the ESC lag and gains")
        ref = _stock_drive_fit(stock, fit)
        got = _drive(drives, fit, dead, (0.0, ref["lag_s"])) if ref is not None else None
        if got is None:
            for f in ("actuators.esc_tau_s", "dynamics.max_speed_mps", "dynamics.stall_force_n"):
                missing[f] = "too little driving with the T265 confident: record more"
        else:
            p, se, _, wins = got
            p0 = ref
            m = len(wins) * 2.0 / 60
            check = _drive(stock, fit, 0.0, (0.0, ref["lag_s"]))
            bias = _bias(check[0], {"esc_tau_s": 0.0, "esc_deadband": 0.0, "battery_sag_per_min": 0.0,
                                    "accel_mps2": p0["accel_mps2"], "max_speed_mps": p0["max_speed_mps"],
                                    "drag_mps2": p0["drag_mps2"]}, p)
            ci = lambda k, v, s=1.0: _interval(v, se[k] * s, bias.get(k, 0.0) * s)  # noqa: E731
            how = "speed output-error fit (the stock twin's own lag after it)"
            put("actuators.esc_tau_s", p["esc_tau_s"], *ci("esc_tau_s", p["esc_tau_s"]), m, how)
            low = np.concatenate([d.action[:, 1] for d in drives])
            if np.sum((low > 0.005) & (low < 0.2)) * (1 / 30) >= 2.0:
                put("dynamics.esc_deadband", p["esc_deadband"], *ci("esc_deadband", p["esc_deadband"]), m,
                    how + ", over low throttles")
            else:
                missing["dynamics.esc_deadband"] = "no low throttles in the data (record with --excite: its coast pulses)"
            s_ = TWIN.dynamics.max_speed_mps / p0["max_speed_mps"]
            put("dynamics.max_speed_mps", p["max_speed_mps"] * s_, *(x * s_ for x in ci("max_speed_mps", p["max_speed_mps"])),
                m, "speed fit, scaled by the stock twin's true over fitted free speed")
            s_ = TWIN.dynamics.stall_force_n / p0["accel_mps2"]
            put("dynamics.stall_force_n", p["accel_mps2"] * s_, *(x * s_ for x in ci("accel_mps2", p["accel_mps2"])), m,
                "speed fit: acceleration at full throttle times the stock twin's mass (mass is not identifiable)")
            body = CarParams()
            s_ = (TWIN.dynamics.stall_force_n / p0["accel_mps2"]) / ((body.mass_kg + 4 * body.wheel_mass_kg) * 9.81)
            v = max(p["drag_mps2"] - p0["drag_mps2"], 0.0)
            put("dynamics.rolling_resistance", v * s_, *(max(x * s_, 0.0) for x in ci("drag_mps2", v)), m,
                "speed fit: steady deceleration beyond the stock twin's")
            v = p["battery_sag_per_min"]
            put("dynamics.battery_sag_per_min", v, *ci("battery_sag_per_min", v), m, "speed fit over the session clock")
        plain = dict(est)  # the fits' own values: each correction step starts from them
        for step in range(cfg.bias_steps if post is not None and ref is not None else 0):
            say(f"bias correction {step + 1}: the same fits on the calibrated twin's replay")
            _correct_bias(plain, est, values, drives, fit, cfg, post, ref, world)
    finally:
        world.close()
    for fld, why in imprecise_fits(est).items():  # a fit the data could not pin down keeps the twin's values
        est.pop(fld, None)
        values.pop(fld, None)
        missing[fld] = why
    profile = build_profile(values, name=f"calibrated:{Path(str(paths if isinstance(paths, (str, Path)) else paths[0])).name}")
    for part in ("dynamics", "actuators", "camera", "track", "t265"):
        for f in dataclasses.fields(getattr(TWIN, part)):
            key = f"{part}.{f.name}"
            if key not in values and key not in missing:
                missing[key] = _WHY.get(key, _WHY.get(part, "not identifiable from commands, T265 and camera stamps"))
    result = Identification(est, profile, missing, minutes, fit_minutes, warnings=warnings, best_guesses=guesses)
    say("fidelity check on held-out drives")
    result.fidelity, result.traces = fidelity(drives, held, profile)
    return result


BIAS_CORRECTED = ("actuators.dead_time_s", "actuators.servo_tau_s", "actuators.esc_tau_s")
"""The profile fields (each a raw parameter of the steering or the drive fit) that the bias correction moves: the dead time and the
lags, where the grey-box models' structure (a first-order ESC after a motor whose back-EMF already lags, for one)
lands the plain fit short on the emulated cars (the ESC lag 0.092 s for 0.12 from a noise-free replay of the
true car)."""


def _correct_bias(plain, est, values, drives, spans, cfg, post, drive_ref, world) -> None:
    """One step of indirect inference (Gourieroux, Monfort & Renault 1993; the iterated bias correction of Kuk
    1995): replay the recorded commands in the twin calibrated by ``values`` (where every value is known), run the
    same fits on that replay, and set each estimate in ``BIAS_CORRECTED`` to ``value + (plain fit on the car -
    the fit on the replay)``, so that the fit would find on the replay what it found on the car; its interval
    moves with it. ``plain``: the estimates of the fits on the car. Modifies ``est`` and ``values``."""
    if not all(k in values for k in BIAS_CORRECTED):
        return
    profile = build_profile(values, name="bias-check")
    sim = _replayed(drives, spans, world, profile)
    steer = _steering(sim, spans, cfg, post)
    drive = _drive(sim, spans, steer[0]["dead_time_s"], (0.0, drive_ref["lag_s"])) if steer is not None else None
    if drive is None:
        return
    found = steer[0] | drive[0]
    for key in BIAS_CORRECTED:
        name = key.partition(".")[2]
        e = plain[key]
        v = max(values[key] + e.value - float(found[name]), 0.0)
        shift = v - e.value
        est[key] = dataclasses.replace(e, value=v, low=max(e.low + shift, 0.0), high=max(e.high + shift, 0.0),
                                       method=e.method + "; bias-corrected on the calibrated twin's replay")
        values[key] = v


PRECISION = {
    "actuators.dead_time_s": 0.25, "actuators.servo_tau_s": 0.3, "dynamics.max_steer_rad": 0.1,
    "actuators.steering_offset": ("abs", 0.02), "dynamics.steer_asymmetry": ("abs", 0.05),
    "actuators.esc_tau_s": 0.4, "dynamics.max_speed_mps": 0.2, "dynamics.stall_force_n": 0.2,
}
"""The widest 95 % interval (half-width) an estimate may have and still be used: relative to its value, or
absolute where marked. Good excited drives give a few per cent (docs/transfer.md); a policy's own drives
with little throttle variation gave +-51 % on the free speed (and a 3.5x error)."""
FIT_GROUPS = {
    "steering": ("actuators.dead_time_s", "actuators.servo_tau_s", "actuators.steering_offset",
                 "actuators.servo_backlash", "dynamics.max_steer_rad", "dynamics.steer_asymmetry"),
    "drive": ("actuators.esc_tau_s", "dynamics.esc_deadband", "dynamics.max_speed_mps", "dynamics.stall_force_n",
              "dynamics.rolling_resistance", "dynamics.battery_sag_per_min"),
}
"""Fields estimated together by one fit: when one of its gated fields is imprecise, the fit as a whole is not
trusted (its parameters trade against each other)."""


def imprecise_fits(est: dict) -> dict[str, str]:
    """``{field: why}`` for every field of a fit (``FIT_GROUPS``) whose gated estimates (``PRECISION``) have an
    interval wider than allowed: the data did not pin the fit down."""
    out = {}
    for group, fields in FIT_GROUPS.items():
        bad = []
        for f in fields:
            if f not in est or f not in PRECISION:
                continue
            e, tol = est[f], PRECISION[f]
            half = (e.high - e.low) / 2
            allowed = tol[1] if isinstance(tol, tuple) else tol * abs(e.value)
            if not (math.isfinite(half) and half <= allowed):
                bad.append(f"{f} {e.value:.4g} [{e.low:.4g}, {e.high:.4g}]")
        if bad:
            why = (f"the {group} fit is not pinned down by these data ({'; '.join(bad)}: wider than "
                   f"{'steering' if group == 'steering' else 'throttle'} excitation would give): kept the twin's value; "
                   f"record longer with --excite{' (its throttle steps and coast pulses)' if group == 'drive' else ''}")
            out.update({f: why for f in fields if f in est})
    return out


_WHY = {
    "dynamics.mass_kg": "mass and force scale together: the stall force carries their ratio",
    "dynamics.cog_height_m": "needs load-transfer measurements", "dynamics.cog_forward_m": "needs wheel loads",
    "dynamics.wheel_mu": "needs driving at the grip limit", "dynamics.mu_spread": "needs driving at the grip limit",
    "dynamics.steer_rate_rad_s": "folded into actuators.servo_rate (the slower of the two shows)",
    "actuators.nominal_steering_gain": "the car's calibration file, not a property of the car",
    "actuators.nominal_throttle_gain": "the car's calibration file, not a property of the car",
    "camera": "the camera's optics and mount need calibration images (a checkerboard), not drives",
    "camera.latency_s": "needs recorded frames", "track": "the track is not identified from the car's motion",
    "t265.accel_noise": "acceleration is not recorded (nav_msgs/Odometry has none)",
}


def build_profile(values: dict[str, float], name: str = "calibrated") -> RealityProfile:
    """The twin with ``values`` ({'part.field': value}) in place, clipped to the profile's valid ranges."""
    d = TWIN.to_dict()
    d["name"] = name
    for key, v in values.items():
        part, fld = key.split(".")
        if part in d and fld in d[part]:
            d[part][fld] = float(v) if not isinstance(d[part][fld], int) else int(round(v))
    for part, fld, lo, hi in _LIMITS:
        d[part][fld] = float(min(max(d[part][fld], lo), hi))
    return profile_from_dict(d, name)


_LIMITS = [("dynamics", "steer_asymmetry", -0.5, 0.5), ("dynamics", "esc_deadband", 0.0, 0.5),
           ("dynamics", "battery_sag_per_min", 0.0, 0.5), ("camera", "latency_s", 0.0, 0.3),
           ("camera", "jitter_s", 0.0, 0.05), ("camera", "drop_rate", 0.0, 0.5), ("t265", "latency_s", 0.0, 0.3),
           ("actuators", "dead_time_s", 0.0, 1.0), ("dynamics", "max_steer_rad", 0.05, 1.0),
           ("dynamics", "max_speed_mps", 0.2, 20.0), ("dynamics", "stall_force_n", 0.5, 100.0)]


# ---------------------------------------------------------------------------- fidelity
def fidelity(drives: list[Drive], held, calibrated: RealityProfile, horizons=(1.0, 3.0)) -> tuple[dict, dict]:
    """Open-loop replays of held-out commands in the stock and the calibrated twin: RMSE of yaw rate and speed
    against the recording, per horizon, and a few traces for the figure."""
    out, traces = {}, {}
    worlds = {name: World(PhysicsConfig(), car_params(CarParams(), p.dynamics))
              for name, p in (("stock", TWIN), ("calibrated", calibrated))}
    try:
        for horizon in horizons:
            err = {"stock": {"yaw_rate": [], "speed": []}, "calibrated": {"yaw_rate": [], "speed": []}}
            n = 0
            for d, (lo, hi) in zip(drives, held):
                t = lo + 0.6
                while t + horizon <= hi and n < 60:
                    tr = d.t265
                    sel = (tr[:, 0] >= t) & (tr[:, 0] < t + horizon) & (tr[:, 8] >= 3)
                    if sel.sum() < 20 or float(_speed(tr[sel])[0]) < 0.2:
                        t += horizon
                        continue
                    meas_w, meas_v = tr[sel, 7], _speed(tr[sel])
                    for name, prof in (("stock", TWIN), ("calibrated", calibrated)):
                        rows = replay(d, prof, t, t + horizon, world=worlds[name])
                        w_ = np.interp(tr[sel, 0], rows[:, 0], rows[:, 2])
                        v_ = np.interp(tr[sel, 0], rows[:, 0], rows[:, 1])
                        err[name]["yaw_rate"].append(w_ - meas_w)
                        err[name]["speed"].append(v_ - meas_v)
                        if horizon == horizons[-1] and n < 4:
                            traces.setdefault(n, {"t": tr[sel, 0] - t, "yaw_rate": meas_w, "speed": meas_v})
                            traces[n][f"{name}_yaw_rate"], traces[n][f"{name}_speed"] = w_, v_
                    n += 1
                    t += horizon
            if n == 0:
                continue
            out[f"{horizon:g}s"] = {"segments": n, **{name: {k: float(np.sqrt(np.mean(np.concatenate(v) ** 2)))
                                                          for k, v in e.items()} for name, e in err.items()}}
    finally:
        for w in worlds.values():
            w.close()
    return out, traces


# ---------------------------------------------------------------------------- output
def run_identify(paths, cfg: IdentifyConfig, progress=None) -> dict:
    """``snowlane identify``: identify, write the profile, its report, the figure and the rerun recording."""
    res = identify(paths, cfg, progress)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(res.profile.to_json())
    report = out.with_name(out.stem + ".report.json")
    d = res.to_dict()
    d["profile_file"] = str(out)
    fig = cfg.figure or str(out.with_name(out.stem + ".fidelity.png"))
    rrd = cfg.rrd or str(out.with_name(out.stem + ".fidelity.rrd"))
    if res.traces:
        from snowlane.transfer.figures import fidelity_figure, fidelity_rrd
        d["figure"] = fidelity_figure(res, fig)
        d["rrd"] = fidelity_rrd(res, rrd)
    report.write_text(json.dumps(d, indent=1))
    d["report"] = str(report)
    return d


def format_identify(d: dict) -> str:
    lines = [f"identified from {d['minutes']:.1f} min ({d['fit_minutes']:.1f} fitted, the rest held out) -> "
             f"{d['profile_file']}", f"  {'field':<34}{'value':>10}   {'95 % interval':<24}{'min':>5}"]
    for k, e in d["estimates"].items():
        lo, hi = e["ci95"]
        lines.append(f"  {k:<34}{e['value']:>10.4g}   [{lo:.4g}, {hi:.4g}]".ljust(72) + f"{e['minutes']:>5.1f}")
    for k, f in d["fidelity"].items():
        s, c = f["stock"], f["calibrated"]
        lines.append(f"  fidelity {k} ({f['segments']} held-out windows): yaw-rate RMSE stock {s['yaw_rate']:.3f} -> "
                     f"calibrated {c['yaw_rate']:.3f} rad/s, speed RMSE {s['speed']:.3f} -> {c['speed']:.3f} m/s")
    lines += [f"  warning: {w}" for w in d["warnings"]]
    lines.append(f"  {len(d['not_identified'])} fields keep the twin's values (see {d['report']})")
    for k, g in d.get("best_guesses", {}).items():
        lo, hi = g["range"]
        lines.append(f"  best guess {k} {g['value']:.4g} (fine-tuning randomises it over [{lo:.4g}, {hi:.4g}])")
    if d.get("figure"):
        lines.append(f"  figure: {d['figure']}   review: snowlane review {d['rrd']}")
    return "\n".join(lines)
