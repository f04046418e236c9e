"""Labels for recorded frames that the project makes itself: the classical labeller, carried by T265 ego-motion.

A real car's frames have no ground truth. :class:`~snowlane.perception.labeller.ClothoidLabeller`
labels the frames whose markings it can follow and refuses the rest (snow, hidden markers,
glare). A refused frame takes its label from its labelled neighbours (within ``window_s``): each
neighbour's centreline, as points in the neighbour's vehicle frame, is moved into this frame by
the T265 poses of the two frames and a cubic is fitted to the points of all neighbours together
(earlier frames saw the road under the car further ahead, later ones the far part nearer).

The odometry also checks the labeller: a frame's own label that disagrees with what its
neighbours' labels say once carried here (by more than ``tolerance_m`` at the look-ahead) is
rejected, as is a carried label whose neighbours disagree among themselves. Only labels the
odometry confirms are carried (two consecutive frames that see the same wrong lane agree with
each other, and nothing else checks them); a carried label needs points from frames that saw the
road now under the car (``carried_near_m``: a parabola extrapolated back from the far field put c0
on sharp curves 6–7 cm outward), and one curve must follow its points (``max_residual_m``: not
the sharp turns of junctions). A label the odometry
confirms is refitted to its own points and its neighbours' together (``fuse``): earlier frames saw
the road now under the car, so c0 is measured there rather than extrapolated. Only what the car
recorded is used: frames, their stamps, T265 samples (and, when the camera is calibrated, its
calibration: frames are then labelled as the twin's camera would see them).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from snowlane.contract.camera import CameraConfig
from snowlane.perception.labeller import ClothoidLabeller
from snowlane.transfer.dataset import Dataset, Drive

CHECK_X = np.array([0.3, 0.6, 0.9])
"""Distances ahead (m) at which labels are compared."""


@dataclass(frozen=True)
class SelfLabelConfig:
    every: int = 1
    """Label every this many frames."""
    window_s: float = 0.5
    """Neighbours within this many seconds carry labels to a frame."""
    tolerance_m: float = 0.03
    """Largest disagreement (m, median over the check distances) between a label and what the odometry carries."""
    min_neighbours: int = 2
    """A carried label needs this many labelled neighbours."""
    camera_latency_s: float = 0.0
    """The camera's capture latency (from ``snowlane identify``, when it was identified)."""
    x_range: tuple[float, float] = (0.2, 1.0)
    """Look-ahead (m) over which labels are sampled and refitted."""
    fuse: bool = True
    """Refit a confirmed label to its own and its neighbours' points (see the module doc)."""
    degree: int = 2
    """Degree of the refitted and carried centrelines (2: c3 = 0; the cubic term is noise over a 1 m view)."""
    keep_unconfirmed: bool = True
    """Keep an own label too few neighbours can confirm (it is never carried to other frames)."""
    max_residual_m: float = 0.02
    """Largest RMS distance of the points from a refitted or carried label (m): beyond it the road bends more than
    the label's polynomial can follow (the sharp turns of junctions), and the frame is not labelled from them."""
    carried_near_m: float = 0.1
    """A carried label needs points this close ahead of the car (m; from frames that saw the road now under it),
    or its c0 is a parabola extrapolated back from the far field."""
    fit_x_m: tuple[float, float] = (-0.2, 1.1)
    """Span (m ahead of the frame) of the own and carried points a refitted or carried label is fitted to."""


@dataclass
class SelfLabels:
    drive: np.ndarray
    """(N,) index into the dataset's drives."""
    index: np.ndarray
    """(N,) step index of the frame within its drive."""
    coefficients: np.ndarray
    """(N, 4) c0..c3 of each accepted label."""
    carried: np.ndarray
    """(N,) True where the label was carried from neighbours (the labeller refused the frame)."""
    counts: dict = field(default_factory=dict)
    """frames, labelled (by the labeller and kept), carried, rejected (by reason), refused (by the labeller's reasons)."""

    def __len__(self) -> int:
        return len(self.index)


def _points(coef: np.ndarray, xs: np.ndarray) -> np.ndarray:
    return np.stack([xs, np.polynomial.polynomial.polyval(xs, coef)], axis=-1)


def _move(points: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Vehicle-frame points of the pose ``src`` (x, y, yaw) into the vehicle frame of ``dst``."""
    c, s = np.cos(src[2]), np.sin(src[2])
    world = np.stack([src[0] + c * points[:, 0] - s * points[:, 1], src[1] + s * points[:, 0] + c * points[:, 1]], -1)
    c, s = np.cos(dst[2]), np.sin(dst[2])
    d = world - dst[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def self_label(ds: Dataset, cfg: SelfLabelConfig = SelfLabelConfig(), camera: CameraConfig | None = None,
               progress=None, transform=None) -> SelfLabels:
    """Label the dataset's frames (see the module doc); ``transform`` maps each frame first (a
    :class:`~snowlane.perception.rectify.Rectifier`, with ``camera`` the camera it renders for)."""
    out = {"drive": [], "index": [], "coef": [], "carried": []}
    counts = {"frames": 0, "labelled": 0, "carried": 0, "rejected": {}, "refused": {}}
    labeller = None
    xs = np.linspace(*cfg.x_range, 12)
    for n, d in enumerate(ds.drives):
        idx = np.flatnonzero(d.has_frame)[::cfg.every]
        if len(idx) < 3 or len(d.t265) < 10:
            continue
        if labeller is None:
            h, w = d.frame(int(idx[0])).shape[:2]
            labeller = ClothoidLabeller(camera or CameraConfig(width=w, height=h))
        own = {}
        for i in idx:
            frame = d.frame(int(i))
            lab = labeller.label(transform(frame) if transform is not None else frame)
            if lab.ok:
                own[int(i)] = np.asarray(lab.coefficients, float)
            else:
                reason = re.sub(r"\d[\d.\-]*", "#", lab.reason.split(" (")[0])  # counted by kind, not by value
                counts["refused"][reason] = counts["refused"].get(reason, 0) + 1
        counts["frames"] += len(idx)
        poses = d.t265_at(d.frame_stamp[idx] - cfg.camera_latency_s)[:, :3]
        pose_of = {int(i): poses[k] for k, i in enumerate(idx)}
        stamp = {int(i): float(d.frame_stamp[i]) for i in idx}
        status = _confirm(own, pose_of, stamp, xs, cfg)
        carriers = np.array(sorted(j for j, v in status.items() if v == "confirmed"))
        for i in idx:
            i = int(i)
            near = carriers[(np.abs(np.array([stamp[j] for j in carriers]) - stamp[i]) <= cfg.window_s)
                            & (carriers != i)] if len(carriers) else carriers
            carried = [_move(_points(own[int(j)], xs), pose_of[int(j)], pose_of[i]) for j in near]
            if i in own:
                if status[i] == "contradicted":
                    _reject(counts, "the odometry contradicts the labeller")
                elif status[i] == "unconfirmed" and not cfg.keep_unconfirmed:
                    _reject(counts, "too few labelled neighbours to confirm it")
                elif status[i] == "confirmed" and cfg.fuse and carried:
                    pts = np.concatenate([_points(own[i], xs), *carried])
                    pts = pts[(pts[:, 0] >= cfg.fit_x_m[0]) & (pts[:, 0] <= cfg.fit_x_m[1])]
                    coef = _fit(pts, cfg.degree)
                    _accept(out, counts, n, i, coef if _residual(pts, coef) <= cfg.max_residual_m else own[i], False)
                else:
                    _accept(out, counts, n, i, own[i], False)
                continue
            if len(carried) < cfg.min_neighbours:
                _reject(counts, "too few labelled neighbours")
                continue
            preds = np.array([np.interp(CHECK_X, p[:, 0], p[:, 1], left=np.nan, right=np.nan) for p in carried])
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # a check distance only one neighbour reaches
                spread = np.nanmax(np.nanstd(preds, axis=0)) if np.isfinite(preds).any() else np.inf
            pts = np.concatenate(carried)
            pts = pts[(pts[:, 0] >= cfg.fit_x_m[0]) & (pts[:, 0] <= cfg.fit_x_m[1])]
            if not np.isfinite(spread) or spread > cfg.tolerance_m:
                _reject(counts, "its neighbours' labels disagree once carried here")
                continue
            if len(pts) < 12 or pts[:, 0].max() - pts[:, 0].min() < 0.6 * (cfg.x_range[1] - cfg.x_range[0]):
                _reject(counts, "the carried labels do not span the look-ahead")
                continue
            if pts[:, 0].min() > cfg.carried_near_m:
                _reject(counts, "no carried label reaches the road under the car")
                continue
            coef = _fit(pts, cfg.degree)
            if _residual(pts, coef) > cfg.max_residual_m:
                _reject(counts, "the carried labels bend more than one curve can follow")
                continue
            _accept(out, counts, n, i, coef, True)
        if progress:
            progress(f"  drive {n + 1}/{len(ds.drives)}: {counts['labelled']} labelled, {counts['carried']} carried")
    coef = np.array(out["coef"], float).reshape(-1, 4)
    return SelfLabels(np.array(out["drive"], int), np.array(out["index"], int), coef, np.array(out["carried"], bool), counts)


@dataclass(frozen=True)
class HindsightConfig:
    every: int = 1
    """Label every this many frames."""
    near_x: tuple[float, float] = (0.0, 0.2)
    """The part of each later frame's perceived centreline (m ahead) that is carried back: near the car, where
    perception is at its best."""
    reach_m: float = 1.0
    """A label needs later frames that reach this far on (the look-ahead it covers)."""
    min_travel_m: float = 0.05
    """Later frames nearer than this are not used (they share the frame's own near-field error)."""
    camera_latency_s: float = 0.0
    """The camera's capture latency (from ``snowlane identify``)."""
    degree: int = 3
    """Degree of the fitted centreline."""
    tolerance_m: float = 0.03
    """Largest RMS residual (m) of the carried points about the fit: larger means the later frames disagree."""
    shape_tolerance_m: float = 0.005
    """Largest part (m, RMS) of that residual that a quintic explains and the cubic does not: larger means the road
    ahead is no cubic (a sharp turn inside a junction), which a label of c0..c3 cannot describe."""


def hindsight_labels(ds: Dataset, near: list[np.ndarray], cfg: HindsightConfig = HindsightConfig()) -> SelfLabels:
    """Labels of the far field from the car's later frames (near-to-far self-supervision, as in Hadsell et al.
    2009): the road a frame sees 1 m ahead is under the car a second later, where its perception is good. Each
    frame's label is a cubic through the near parts (``near_x``) of the centrelines the car perceived at its later
    frames, moved into this frame by the T265 poses; it covers curves and junctions, where the labeller refuses.

    ``near``: per drive, (F, 4) perceived c0..c3 at each of its frames (``np.flatnonzero(d.has_frame)`` order)."""
    out = {"drive": [], "index": [], "coef": [], "carried": []}
    counts = {"frames": 0, "labelled": 0, "carried": 0, "rejected": {}, "refused": {}}
    xs = np.linspace(*cfg.near_x, 3)
    if len(near) != len(ds.drives):
        raise ValueError(f"near-field centrelines for {len(near)} drives, the dataset has {len(ds.drives)}")
    for n, (d, coef) in enumerate(zip(ds.drives, near)):
        idx = np.flatnonzero(d.has_frame)
        coef = np.asarray(coef, float)
        if coef.shape != (len(idx), 4):
            raise ValueError(f"drive {n}: near-field centrelines of shape {coef.shape}, expected ({len(idx)}, 4)")
        counts["frames"] += len(idx[::cfg.every])
        if len(idx) < 3 or len(d.t265) < 10:
            _reject(counts, "no T265 poses", len(idx[::cfg.every]))
            continue
        poses = d.t265_at(d.frame_stamp[idx] - cfg.camera_latency_s)[:, :3]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])
        pts = np.stack([np.broadcast_to(xs, (len(idx), len(xs))), coef @ (xs[None, :] ** np.arange(4)[:, None])], -1)
        for k in range(0, len(idx), cfg.every):
            ahead = s - s[k]
            if ahead[-1] < cfg.reach_m:
                _reject(counts, "the car did not drive the look-ahead on before the drive ended")
                continue
            js = np.flatnonzero((ahead >= cfg.min_travel_m) & (ahead <= cfg.reach_m))
            js = js[js > k]
            if len(js) < 4:
                _reject(counts, "too few later frames")
                continue
            moved = np.concatenate([_move(pts[j], poses[j], poses[k]) for j in js])
            if moved[:, 0].max() < cfg.reach_m or moved[:, 0].min() > 0.25:
                _reject(counts, "the later frames do not span the look-ahead")
                continue
            c = _fit(moved, cfg.degree)
            misfit = np.mean((moved[:, 1] - np.polynomial.polynomial.polyval(moved[:, 0], c)) ** 2)
            if misfit > cfg.tolerance_m ** 2:
                _reject(counts, "the later frames disagree")
                continue
            fine = np.polynomial.polynomial.polyfit(moved[:, 0], moved[:, 1], 5)
            if misfit - np.mean((moved[:, 1] - np.polynomial.polynomial.polyval(moved[:, 0], fine)) ** 2) \
                    > cfg.shape_tolerance_m ** 2:
                _reject(counts, "the road ahead bends more than a cubic can follow")
                continue
            _accept(out, counts, n, int(idx[k]), c, True)
    coef = np.array(out["coef"], float).reshape(-1, 4)
    return SelfLabels(np.array(out["drive"], int), np.array(out["index"], int), coef, np.array(out["carried"], bool), counts)


def add_labels(labels: SelfLabels, extra: SelfLabels, name: str) -> SelfLabels:
    """``labels`` with ``extra``'s labels of the frames it has none for (counted as ``name``), in drive and frame
    order."""
    have = set(zip(labels.drive.tolist(), labels.index.tolist()))
    new = np.array([(n, i) not in have for n, i in zip(extra.drive.tolist(), extra.index.tolist())], bool)
    drive = np.concatenate([labels.drive, extra.drive[new]])
    index = np.concatenate([labels.index, extra.index[new]])
    order = np.lexsort((index, drive))
    counts = {**labels.counts, name: int(new.sum())}
    return SelfLabels(drive[order], index[order], np.concatenate([labels.coefficients, extra.coefficients[new]])[order],
                      np.concatenate([labels.carried, np.ones(int(new.sum()), bool)])[order], counts)


def _confirm(own: dict, pose_of: dict, stamp: dict, xs: np.ndarray, cfg: SelfLabelConfig) -> dict[int, str]:
    """Each own label's standing with the odometry: 'confirmed' (at least ``min_neighbours`` labelled neighbours,
    carried here, agree with it), 'contradicted' (they disagree) or 'unconfirmed' (too few neighbours to tell).
    Only confirmed labels are carried to other frames: consecutive frames that see the same wrong lane agree with
    each other, and carried to a stretch the labeller refuses, two of them made its labels 15 cm off."""
    labelled = np.array(sorted(own))
    times = np.array([stamp[j] for j in labelled])
    status = {}
    for i in labelled:
        near = labelled[(np.abs(times - stamp[int(i)]) <= cfg.window_s) & (labelled != i)]
        if len(near) < cfg.min_neighbours:
            status[int(i)] = "unconfirmed"
            continue
        preds = [np.interp(CHECK_X, p[:, 0], p[:, 1], left=np.nan, right=np.nan)
                 for p in (_move(_points(own[int(j)], xs), pose_of[int(j)], pose_of[int(i)]) for j in near)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # no neighbour reaches a check distance
            dev = np.nanmedian(np.abs(np.nanmedian(np.array(preds), axis=0) - np.polynomial.polynomial.polyval(CHECK_X, own[int(i)])))
        status[int(i)] = "contradicted" if np.isfinite(dev) and dev > cfg.tolerance_m else "confirmed"
    return status


def _residual(pts: np.ndarray, coef: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.polynomial.polynomial.polyval(pts[:, 0], coef) - pts[:, 1]) ** 2)))


def _fit(pts: np.ndarray, degree: int) -> np.ndarray:
    """c0..c3 of a polynomial of ``degree`` through vehicle-frame points."""
    return np.pad(np.polynomial.polynomial.polyfit(pts[:, 0], pts[:, 1], degree), (0, 3 - degree))


def _accept(out, counts, n, i, coef, carried) -> None:
    out["drive"].append(n)
    out["index"].append(i)
    out["coef"].append(coef)
    out["carried"].append(carried)
    counts["carried" if carried else "labelled"] += 1


def _reject(counts, reason: str, n: int = 1) -> None:
    counts["rejected"][reason] = counts["rejected"].get(reason, 0) + n


def frames_of(ds: Dataset, labels: SelfLabels, transform=None) -> list[np.ndarray]:
    """The labelled frames, in the labels' order (each through ``transform`` when one is given)."""
    drives: list[Drive] = ds.drives
    frames = (drives[n].frame(int(i)) for n, i in zip(labels.drive, labels.index))
    return [transform(f) if transform is not None else f for f in frames]
