"""The car's perception error, identified from its own frames (the model and the twin that plays it:
:mod:`snowlane.sim.perception_error`).

The gap between a twin and a real track is mostly perception (``docs/reality.md``: the mats and the
camera's geometry cause nearly all of tatami's departures; dynamics and actuators little). A twin
calibrated by ``snowlane identify`` has the car's actuators but the twin's camera and floor, so a
policy fine-tuned in it never meets the errors the car's perception makes on the real track. This
module measures those errors on recorded frames and plays them into the twin: a *perception error
model* in the sense of Piazzoni et al. (2020, "Modeling perception errors towards robust decision
making in autonomous vehicles"), fitted here without any truth.

**Fitting** (:func:`fit_error_model`). The frames of the recordings that the classical labeller accepts
are labelled (:mod:`snowlane.transfer.selflabel`, each frame's own label: not fused with or carried
from neighbours, whose errors would be smooth in time like the perception's) and run through the
car's perception (the adapted DCNN, the camera calibration). Errors are taken as
the lateral position of the perceived centreline minus the label's at ``OFFSETS_X`` (0, 1/3, 2/3, 1 m
ahead; four points fix a cubic), and modelled as

    e_t = mu + G y_t + r_t,        r_t = rho r_{t-1} + sqrt(1 - rho^2) w_t,   w_t ~ N(0, S)

with ``y_t`` the label's positions at the same points: a bias ``mu``, a gain error ``G`` (ridge
least squares: a perception that reads an off-centre car as more centred than it is has G < 0 on the
diagonal) and coloured noise of stationary covariance ``S`` and per-frame correlation ``rho`` (one
for all points, so the stationary covariance is exactly S). Use drives the DCNN was not fine-tuned
on, or its error is underestimated. The labels' own noise is estimated from their second differences
over consecutive frames and corrected for (errors in variables, :func:`fit_errors`). The labeller
accepts mostly straight stretches with both markings in view, so the model describes those: on
curves the car's far-field error is far larger than it says (measured in ``docs/transfer.md``).

**Playing it**: :class:`snowlane.sim.perception_error.ModelledPerception` (``--inputs modelled``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict

import numpy as np

from snowlane.perception.centerline import load_centerline, predict
from snowlane.sim.perception_error import _V, OFFSETS_X, PerceptionErrorModel


# ---------------------------------------------------------------------------- fitting
def fit_errors(errors: np.ndarray, truth: np.ndarray, pair_index: np.ndarray, ridge: float = 1e-3,
               frame_dt_s: float = 1 / 30, frames: int | None = None, source: str = "",
               label_noise_cov: np.ndarray | None = None) -> PerceptionErrorModel:
    """The model from errors and labels at OFFSETS_X ((N, 4) each) and ``pair_index`` ((P, 2): rows that are
    consecutive frames of one drive). ``label_noise_cov`` (4x4): the labels' own error covariance, corrected for
    (errors in variables): a label's error n enters both the regressor (y = t + n) and the error (e = p - t - n),
    so plain least squares reads label noise as a negative gain, strongest where the car's true offsets vary
    least (near the car). With it, cov(e, y) = G cov(t) - N and cov(y) = cov(t) + N are solved for G."""
    e, y = np.asarray(errors, float), np.asarray(truth, float)
    if len(e) < 20:
        raise ValueError(f"only {len(e)} labelled frames: a perception error model needs at least 20 "
                         f"(record drives where the lane markings are visible most of the time)")
    noise = np.zeros((4, 4)) if label_noise_cov is None else np.asarray(label_noise_cov, float)
    ym = y.mean(0)
    yc, ec = y - ym, e - e.mean(0)
    n = len(y)
    cyy, cey = yc.T @ yc / n, ec.T @ yc / n
    # the truth's covariance, kept positive definite; ridge scaled to the labels' spread: a drive that stays
    # centred identifies no gain
    w, v = np.linalg.eigh(cyy - noise)
    ctt = (v * np.clip(w, 0.1 * np.clip(np.linalg.eigvalsh(cyy), 0, None).min() + 1e-12, None)) @ v.T
    g = np.linalg.solve(ctt + (ridge + 1e-12) * np.eye(4), (cey + noise).T).T
    mu = e.mean(0) - g @ ym
    r = e - mu - y @ g.T
    cov = np.cov(r.T) if len(r) > 1 else np.zeros((4, 4))
    ig = np.eye(4) + g
    cov = cov - ig @ noise @ ig.T  # what the labels' own noise adds to the residual
    w, v = np.linalg.eigh((cov + cov.T) / 2)
    cov = (v * np.clip(w, 0.0, None)) @ v.T
    cov = (cov + cov.T) / 2
    rho = 0.0
    if len(pair_index) and np.trace(cov) > 0:  # lag-1 covariance over the noise's own variance (labels' removed:
        a, b = r[pair_index[:, 0]], r[pair_index[:, 1]]  # white label noise adds to the variance, not the lag)
        ac = a - a.mean(0)
        rho = float(np.clip((ac * (b - b.mean(0))).sum() / len(a) / np.trace(cov), 0.0, 0.995))
    model = PerceptionErrorModel(tuple(mu.tolist()), tuple(map(tuple, g.tolist())), tuple(map(tuple, cov.tolist())),
                                 rho, frames=int(frames if frames is not None else len(e)), pairs=int(len(pair_index)),
                                 frame_dt_s=float(frame_dt_s), source=source)
    model.validate()
    return model


LABELS = ("hindsight", "labeller")


def fit_error_model(paths, centerline_weights: str = "", camera_calibration: str = "", minutes: float = 0.0,
                    every: int = 1, progress=None, labels: str = "hindsight") -> tuple[PerceptionErrorModel, dict]:
    """Fit the model on the recordings under ``paths`` (frames, T265, stamps only); (model, report).

    ``labels``: 'hindsight' (the default: each frame's centreline from the car's own perception of the road near
    it a moment later, carried back by the T265, :func:`~snowlane.transfer.selflabel.hindsight_labels`; covers
    curves and junctions) or 'labeller' (the classical labeller's own label of each frame it accepts: mostly
    straight stretches, so the far-field error on curves is missed)."""
    from snowlane.perception.centerline import SHIPPED_WEIGHTS
    from snowlane.transfer.dataset import first_minutes, load
    from snowlane.transfer.perception import _inputs, perceive_drives, rectification
    from snowlane.transfer.selflabel import HindsightConfig, SelfLabelConfig, frames_of, hindsight_labels, self_label

    if labels not in LABELS:
        raise ValueError(f"labels must be one of {', '.join(LABELS)}, not {labels!r}")
    say = progress or (lambda msg: None)
    ds = load(paths).require_drives()
    if minutes > 0:
        ds.drives = first_minutes(ds.drives, minutes)
    rectify, camera = rectification(ds, camera_calibration)
    model = load_centerline(centerline_weights or SHIPPED_WEIGHTS)
    size = int(model.input_hw[0])
    if labels == "hindsight":
        say(f"perceiving every frame of {len(ds.drives)} drive(s) for hindsight labels")
        near = perceive_drives(ds, model, rectify)
        found = hindsight_labels(ds, near, HindsightConfig(every=every))
        pos = [{int(i): k for k, i in enumerate(np.flatnonzero(d.has_frame))} for d in ds.drives]
        pred = np.array([near[n][pos[n][int(i)]] for n, i in zip(found.drive, found.index)], float).reshape(-1, 4)
    else:
        say(f"self-labelling the frames of {len(ds.drives)} drive(s) for the perception error model")
        # the labeller's own labels, each from its own frame (not fused with or carried from neighbours: their
        # errors would then be smooth in time and could not be told from the perception's)
        found = self_label(ds, SelfLabelConfig(every=every, fuse=False), camera=camera, progress=say, transform=rectify)
        own = ~found.carried
        found = dataclasses.replace(found, drive=found.drive[own], index=found.index[own],
                                    coefficients=found.coefficients[own], carried=found.carried[own])
    if len(found) < 20:
        c = found.counts
        raise ValueError(f"only {len(found)} frames could be labelled ({c['frames']} looked at; refused: {c['refused']}; "
                         f"rejected: {c['rejected']}): record drives where the lane markings are visible most of the time")
    if labels == "labeller":
        say(f"perceiving {len(found)} labelled frames")
        pred = predict(model, _inputs(frames_of(ds, found, rectify), size, None))
    y = found.coefficients @ _V
    e = np.asarray(pred, float) @ _V - y
    # consecutive labelled frames of one drive, `every` steps apart
    pairs = []
    for k in range(len(found) - 1):
        if found.drive[k] == found.drive[k + 1] and found.index[k + 1] - found.index[k] == every:
            pairs.append((k, k + 1))
    # the labels' own noise from their second differences over consecutive frames (the true centreline moves
    # smoothly in the car's frame: ~1 mm of curvature per frame at JetRacer speeds; white noise gives 6 N)
    triples = np.array([(a, b, c) for (a, b), (b2, c) in zip(pairs, pairs[1:]) if b == b2], int).reshape(-1, 3)
    label_noise = np.zeros((4, 4))
    if len(triples) >= 20:
        sd = y[triples[:, 0]] - 2 * y[triples[:, 1]] + y[triples[:, 2]]
        label_noise = sd.T @ sd / len(sd) / 6.0
    dt = _frame_period(ds) * every
    fitted = fit_errors(e, y, np.array(pairs, int).reshape(-1, 2), frame_dt_s=dt, frames=len(found),
                        label_noise_cov=label_noise,
                        source=f"weights={centerline_weights or 'shipped'} calibration={camera_calibration or 'none'} "
                               f"data={', '.join(map(str, paths if isinstance(paths, list | tuple) else [paths]))}")
    if every > 1:  # rho per frame from rho per `every` frames
        fitted = PerceptionErrorModel(**{**asdict(fitted), "rho": float(fitted.rho ** (1.0 / every)),
                                         "frame_dt_s": dt / every})
    rms = np.sqrt((e ** 2).mean(0))
    report = {"frames_labelled": int(len(found)), "label_source": labels, "labels": found.counts, "pairs": len(pairs),
              "error_rms_m": dict(zip(map(_fmt_x, OFFSETS_X), rms.tolist())),
              "noise_rms_m": dict(zip(map(_fmt_x, OFFSETS_X), fitted.stationary_rms_m())),
              "mean_m": dict(zip(map(_fmt_x, OFFSETS_X), fitted.mean_m)),
              "gain_diagonal": np.diag(np.asarray(fitted.gain)).tolist(), "rho": fitted.rho,
              "label_noise_rms_m": dict(zip(map(_fmt_x, OFFSETS_X), np.sqrt(np.diag(label_noise)).tolist()))}
    return fitted, report


def _fmt_x(x: float) -> str:
    return f"{x:.2f}"


def _frame_period(ds) -> float:
    """The recordings' median frame period (s), 1/30 when it cannot be told."""
    gaps = []
    for d in ds.drives:
        idx = np.flatnonzero(d.has_frame)
        if len(idx) > 1:
            gaps.append(np.diff(np.asarray(d.frame_stamp, float)[idx]) / np.diff(idx))  # per step
    g = np.concatenate(gaps) if gaps else np.array([])
    g = g[(g > 0) & np.isfinite(g)]
    return float(np.median(g)) if len(g) else 1 / 30
