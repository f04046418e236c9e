"""``snowlane fine-tune perception``: adapt the centreline DCNN to a car's own frames (the paper's "modifying the
perception layers").

When the car's camera is calibrated (``--camera-calibration``, :mod:`snowlane.perception.rectify`),
frames are first rectified to the twin's camera, so the network only has to learn what the
reality's surface and light look like, not its lens and mount. The frames are labelled by
:mod:`snowlane.transfer.selflabel` (the classical labeller, labels carried by T265 ego-motion, an
odometry consistency check); the sim-trained DCNN is then fine-tuned on them with its own loss, a
small learning rate and the colour augmentation it was trained with (only the ``layers`` chosen),
every batch part recorded frames and part twin frames rendered for rehearsal (so it does not forget
the twin). A tenth of the drives is held out, and other twin frames are rendered to measure the
forgetting: what is kept is the checkpoint, or its interpolation toward the start weights (WiSE-FT),
best on the held-out drives among those at most ``twin_tolerance`` worse on the twin. Of the car it
reads only what the car recorded. The weights it writes load wherever the shipped ones do
(``hil car --centerline-weights``, ``PerceptionPipeline(centerline_weights=...)``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from snowlane.perception.centerline import SHIPPED_WEIGHTS, _augment, lateral_offsets, load_centerline, loss_fn, predict, to_tensor
from snowlane.perception.desnow import SHIPPED_WEIGHTS as DESNOW_WEIGHTS
from snowlane.perception.desnow import load_desnow
from snowlane.perception.rectify import CameraCalibration, TwinView
from snowlane.perception.views import bent_views, random_shifted_views
from snowlane.sim.dataset import rehearsal_frames
from snowlane.sim.snow import SNOW_LEVELS, snow_over, snow_preset, snowier
from snowlane.transfer.dataset import first_minutes, load
from snowlane.transfer.selflabel import HindsightConfig, SelfLabelConfig, add_labels, frames_of, hindsight_labels, self_label


@dataclass(frozen=True)
class PerceptionTuneConfig:
    """Arguments of ``snowlane fine-tune perception``."""

    out: str = "runs/transfer/centerline.pt"
    """The fine-tuned centreline weights (a report goes beside them, as <name>.report.json)."""
    weights: str = ""
    """Start from these centreline weights (default: the shipped, sim-trained ones)."""
    desnow: bool = False
    """Fine-tune on desnowed frames (for a car that runs the desnowing net; measure whether it earns its cost)."""
    minutes: float = 5.0
    """Use at most the first this many minutes of each recording."""
    steps: int = 800
    batch: int = 32
    lr: float = 3e-4
    l2sp: float = 30.0
    """Weight of L2-SP's penalty (Li et al. 2018): ``l2sp * sum((w - w_start)^2)`` over the layers that learn, which
    keeps them near the sim-trained weights they started from (0: none; 30 closed more of tatami's gap over three
    seeds than 0 and keeps the twin's frames within 10 %; for driving, 0 with 'all' layers and moved views reads
    the car's offset better and forgets more of the twin: docs/transfer.md, session 30)."""
    seed: int = 0
    every: int = 2
    """Label every this many frames (neighbouring frames are nearly the same picture)."""
    camera_latency_s: float = 0.0
    """The camera's capture latency, for carrying labels by odometry (from 'snowlane identify' where it was identified)."""
    rehearsal: int = 6000
    """Labelled twin frames rendered for rehearsal (0: none): every batch is part recorded frames, part twin
    frames (``rehearsal_share``), so the network learns the reality without forgetting the twin."""
    layers: str = "early"
    """Which layers learn: 'all', 'encoder' (the convolutions and their fusion; the head that maps features to
    coefficients keeps the twin's geometry), 'early' (the first two convolution stages: appearance only; closes the
    most of tatami's error on held-out frames within the twin's 10 %) or 'stem' (the first stage alone). With moved
    views, 'all' reads the car's offset on tatami best (docs/transfer.md, session 30)."""
    rehearsal_share: float = 0.75
    """The share of each batch that is rehearsed twin frames."""
    twin_check: int = 600
    """Other twin frames (drawn apart from the rehearsal's) on which the forgetting is measured (0: not measured)."""
    twin_tolerance: float = 0.10
    """The weights kept may be at most this much (relative) worse than the starting ones on the twin check frames,
    in every band of road curvature (``CURVE_BANDS``) as well as over all of them: among the checkpoints and their
    interpolations toward the start (WiSE-FT), the best on the held-out recorded frames within it."""
    camera_calibration: str = ""
    """The car camera's calibration ('snowlane camera calibrate'): frames are labelled and learnt as the twin's
    camera would see them, and the weights are then for a pipeline given the same calibration."""
    shift_m: float = 0.0
    """Views moved sideways (up to this, m) and turned (up to ``shift_yaw_rad``) for half the recorded and half the
    rehearsed twin frames of a batch, their labels moved with them (:func:`shifted_views`): a driver keeps the car
    near the centre, and a net that only sees that learns to report it (0: off). The held-out and twin check frames
    are then scored as they are and moved (a fixed draw), so the weights kept are ones that follow the offset. The
    move assumes the twin's camera: frames rectified by ``camera_calibration``."""
    shift_yaw_rad: float = 0.08
    """Largest turn of a moved view (rad)."""
    bend: float = 0.0
    """The same half of the recorded frames also bent into curves of up to this curvature (1/m), their labels bent
    with them (:func:`bent_views`), before any shift (0: off): the labelled frames of a reality are mostly straight
    road, the car leaves the lane on its curves. Assumes the twin's camera, as ``shift_m`` does."""
    snow: str = ""
    """Lay up to this snow level's cover, drifts, haze and flakes (``light`` or ``heavy``; '' off) over half the
    recorded frames of each batch, each at a random strength (:func:`~snowlane.sim.snow.snow_over`, in the frame's
    own colours; labels unchanged): a car's labelled frames come from the weather it was recorded in, mostly a
    lighter snow than the one it must drive in, since the labeller needs the markings. The held-out frames are then
    scored as recorded and snowed (a fixed draw). Assumes the twin's camera, as ``shift_m`` does. Measured on tatami:
    no gain (the adapted net reads heavy snow nearly as it reads light; docs/transfer.md, session 30)."""
    hindsight: bool = False
    """Also label the frames the labeller and the carried labels leave out (curves, junctions) by hindsight: the
    starting weights' near-field centreline at the car's later frames, carried back by the T265
    (:func:`~snowlane.transfer.selflabel.hindsight_labels`)."""

    def validate(self) -> None:
        if self.steps < 1 or self.batch < 2 or self.every < 1:
            raise ValueError("steps >= 1, batch >= 2 and every >= 1 are needed")
        if not (self.lr > 0 and math.isfinite(self.lr)) or self.minutes <= 0:
            raise ValueError("lr and minutes must be positive")
        if self.layers not in LAYERS:
            raise ValueError(f"layers must be one of {', '.join(LAYERS)}, not {self.layers!r}")
        if not 0 < self.rehearsal_share < 1:
            raise ValueError(f"rehearsal_share must be in (0, 1), not {self.rehearsal_share}")
        if not (self.l2sp >= 0 and math.isfinite(self.l2sp)):
            raise ValueError(f"l2sp must be >= 0, not {self.l2sp}")
        if self.rehearsal < 0 or self.twin_check < 0 or not (0 <= self.twin_tolerance < 10):
            raise ValueError("rehearsal and twin_check must be >= 0, twin_tolerance in [0, 10)")
        if not 0 <= self.bend <= 1.0:
            raise ValueError(f"bend must be in [0, 1] 1/m, not {self.bend}")
        if self.snow and self.snow not in SNOW_LEVELS[1:]:
            raise ValueError(f"snow must be one of {', '.join(SNOW_LEVELS[1:])} (or empty: off), not {self.snow!r}")
        if not (0 <= self.shift_m <= 0.2 and 0 <= self.shift_yaw_rad <= 0.3):
            raise ValueError(f"shift_m must be in [0, 0.2] m and shift_yaw_rad in [0, 0.3] rad, "
                             f"not {self.shift_m} and {self.shift_yaw_rad}")


LAYERS = ("all", "encoder", "early", "stem")
CHECK_SEED = 10_000
"""The twin check frames are drawn with seed CHECK_SEED + seed, apart from the rehearsal's (seed)."""
INTERPOLATION = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""Weights tried between the start (0) and the best checkpoint (1)."""
CURVE_BANDS = 3
"""The twin check frames are split into this many equal bands by the curvature of their road (|c2|), and the
tolerance holds in each: a reality's labels come mostly from straight road, and a loss on curves that an
average over mostly straight frames hides would show on a town that bends more (measured: docs/transfer.md)."""


@dataclass
class Candidate:
    """A set of weights fine-tuning could keep: its step, interpolation toward the start, and errors (m)."""

    step: int
    alpha: float
    recorded: float
    twin: float
    state: dict
    bands: tuple = ()
    """The twin check error (m) in each curvature band, straightest first (empty: not measured)."""

    def within(self, start: "Candidate", tolerance: float) -> bool:
        """At most ``tolerance`` (relative) worse than ``start`` on the twin, over all check frames and in every band
        (true where the twin was not measured)."""
        pairs = [(self.twin, start.twin), *zip(self.bands, start.bands)]
        return not any(now > before * (1 + tolerance) for now, before in pairs)


def curvature_edges(coef) -> list[float]:
    """The |c2| values that split frames into ``CURVE_BANDS`` bands of equal count."""
    return [float(q) for q in np.quantile(np.abs(np.asarray(coef)[:, 2]), np.arange(1, CURVE_BANDS) / CURVE_BANDS)]


def curvature_bands(coef) -> list[np.ndarray]:
    """Boolean masks of the frames in each curvature band, straightest first."""
    c2 = np.abs(np.asarray(coef)[:, 2])
    edges = [-np.inf, *curvature_edges(coef), np.inf]
    return [(c2 > lo) & (c2 <= hi) for lo, hi in zip(edges[:-1], edges[1:])]


def interpolate(start: dict, end: dict, alpha: float) -> dict:
    """(1 - alpha) * start + alpha * end for every floating tensor (counters are the end's)."""
    return {k: torch.lerp(start[k], v, alpha) if v.is_floating_point() else v for k, v in end.items()}


def trainable(model, layers: str) -> list:
    """The parameters fine-tuning updates; the others are frozen (their batch-norm statistics too)."""
    parts = {"all": [model], "encoder": [model.stages, model.fuse], "early": list(model.stages[:2]),
             "stem": [model.stages[0]]}[layers]
    keep = {id(p) for part in parts for p in part.parameters()}
    for mod in model.modules():
        own = list(mod.parameters(recurse=False))
        if own and not any(id(p) in keep for p in own):
            for p in own:
                p.requires_grad_(False)
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.momentum = 0.0  # running statistics stay the twin's
    return [p for p in model.parameters() if id(p) in keep]


def _moved(x: np.ndarray, y, rng, cfg: PerceptionTuneConfig):
    """:func:`~snowlane.perception.views.random_shifted_views` of ``x`` within the config's ``shift_m`` and ``shift_yaw_rad``."""
    return random_shifted_views(x, y, rng, cfg.shift_m, cfg.shift_yaw_rad)


def _with_moved(x: np.ndarray, y, cfg: PerceptionTuneConfig, seed: int):
    """Frames and labels followed by a copy of each moved by a fixed draw (:func:`_moved`)."""
    y = np.asarray(y)
    mx, my = _moved(x, y, np.random.default_rng(seed), cfg)
    return np.concatenate([x, mx]), np.concatenate([y, my]).astype(y.dtype)


def _snowed(x: np.ndarray, rng, level: str) -> np.ndarray:
    """Each frame of ``x`` with up to ``level``'s snow laid over it, at a strength drawn uniformly in [0, 1]."""
    cfg = snow_preset(level)
    return np.stack([snow_over(f, snowier(cfg, float(rng.uniform())), rng) for f in x])


def _inputs(frames: list[np.ndarray], size: int, desnow) -> np.ndarray:
    """Frames as the DCNN sees them in the pipeline: resized (and desnowed)."""
    out = np.stack([f if f.shape[:2] == (size, size) else cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA)
                    for f in frames])
    if desnow is None:
        return out
    with torch.inference_mode():
        res = []
        for k in range(0, len(out), 32):
            x = desnow(to_tensor(out[k:k + 32]))
            res.append((x.permute(0, 2, 3, 1).numpy() * 255.0 + 0.5).astype(np.uint8))
    return np.concatenate(res)


def perceive_drives(ds, model, rectify=None, desnow=None, chunk: int = 512) -> list[np.ndarray]:
    """Per drive, (F, 4) c0..c3 the DCNN reads from each of its frames (``np.flatnonzero(d.has_frame)`` order),
    in chunks: a long drive's frames need not all be in memory."""
    size, out = int(model.input_hw[0]), []
    for d in ds.drives:
        idx, parts = np.flatnonzero(d.has_frame), [np.zeros((0, 4), np.float32)]
        for k in range(0, len(idx), chunk):
            frames = [d.frame(int(i)) for i in idx[k:k + chunk]]
            parts.append(predict(model, _inputs([rectify(f) for f in frames] if rectify is not None else frames,
                                                size, desnow)))
        out.append(np.concatenate(parts))
    return out


def rectification(ds, camera_calibration: str):
    """(rectify, camera) for a dataset's frames: the calibration's view through the twin's camera at the frames'
    size and that camera (for labelling), or (None, None) without a calibration."""
    if not camera_calibration:
        return None, None
    cal = CameraCalibration.load(camera_calibration)
    first = next(ds.frames(), None)
    h, w = first[2].shape[:2] if first is not None else (cal.height, cal.width)
    rectify = TwinView(cal)
    return rectify, rectify.rectifier(w, h).target


def fine_tune_perception(paths, cfg: PerceptionTuneConfig = PerceptionTuneConfig(), progress=None) -> dict:
    cfg.validate()
    say = progress or (lambda msg: None)
    t0 = time.time()
    ds = load(paths).require_drives()
    ds.drives = first_minutes(ds.drives, cfg.minutes)
    say(f"self-labelling the frames of {len(ds.drives)} drive(s)")
    rectify, camera = rectification(ds, cfg.camera_calibration)
    labels = self_label(ds, SelfLabelConfig(every=cfg.every, camera_latency_s=cfg.camera_latency_s), camera=camera,
                        progress=say, transform=rectify)
    model = load_centerline(cfg.weights or SHIPPED_WEIGHTS)
    size = int(model.input_hw[0])
    desnow = load_desnow(DESNOW_WEIGHTS) if cfg.desnow else None
    if cfg.hindsight:
        say("perceiving every frame near the car for hindsight labels")
        near = perceive_drives(ds, model, rectify, desnow)
        labels = add_labels(labels, hindsight_labels(ds, near, HindsightConfig(
            every=cfg.every, camera_latency_s=cfg.camera_latency_s)), "hindsight")
    c = labels.counts
    if len(labels) < 50:
        raise ValueError(f"only {len(labels)} frames could be labelled ({c['frames']} looked at; refused: {c['refused']}; "
                         f"rejected: {c['rejected']}): record drives where the lane markings are visible most of the time")
    say(f"{len(labels)} labels ({c['labelled']} by the labeller, {c['carried']} carried"
        + (f", {c['hindsight']} by hindsight" if "hindsight" in c else "") + "); preparing inputs")
    x = _inputs(frames_of(ds, labels, rectify), size, desnow)
    y = labels.coefficients.astype(np.float32)
    # hold out a tenth of the drives (whole drives: neighbouring frames are near copies)
    rng = np.random.default_rng(cfg.seed)
    drives = np.unique(labels.drive)
    held = set(rng.choice(drives, size=max(1, len(drives) // 10), replace=False).tolist()) if len(drives) > 1 else set()
    val = np.isin(labels.drive, list(held)) if held else (np.arange(len(y)) % 10 == 0)
    tx, ty, vx, vy = x[~val], y[~val], x[val], y[val]
    rx = ry = None
    if cfg.rehearsal > 0:
        say(f"rendering {cfg.rehearsal} twin frames to rehearse")
        frames, coef = rehearsal_frames(cfg.rehearsal, size, cfg.seed)
        rx, ry = (_inputs(list(frames), size, desnow) if desnow is not None else frames), torch.as_tensor(coef)
    cx = cy = None
    if cfg.twin_check > 0:
        say(f"rendering {cfg.twin_check} other twin frames to measure the forgetting on")
        frames, cy = rehearsal_frames(cfg.twin_check, size, CHECK_SEED + cfg.seed)
        cx = _inputs(list(frames), size, desnow) if desnow is not None else frames
    held_out_recorded = len(vx)
    if cfg.shift_m > 0:  # score the weights on the frames moved too: a driver's frames are near the centre, and
        vx, vy = _with_moved(vx, vy, cfg, cfg.seed + 1)  # weights that report the car centred score well on them
        if cx is not None:
            cx, cy = _with_moved(cx, cy, cfg, cfg.seed + 2)
    if cfg.snow:  # and as snowed: weights that read only the recording's weather score well on it
        vx, vy = np.concatenate([vx, _snowed(vx, np.random.default_rng(cfg.seed + 3), cfg.snow)]), np.concatenate([vy, vy])
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model.train()
    params = trainable(model, cfg.layers)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-4)
    start_params = [p.detach().clone() for p in params]
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    yt = torch.as_tensor(ty)

    def sq_err(xs, ys) -> np.ndarray:
        """Squared lateral offset error (m²) at 0, 0.5 and 1 m, per frame (n, 3)."""
        return (lateral_offsets(predict(model, xs)) - lateral_offsets(ys)) ** 2

    bands = [b for b in curvature_bands(cy) if b.any()] if cx is not None else []  # (ties can empty one)

    def scored(step: int, alpha: float = 1.0) -> Candidate:
        """The model as it is now, scored on the held-out self-labels and (where measured) the twin check frames."""
        recorded = float(np.sqrt(np.mean(sq_err(vx, vy))))
        twin, per_band = float("nan"), ()
        if cx is not None:
            e = sq_err(cx, cy)
            twin, per_band = float(np.sqrt(np.mean(e))), tuple(float(np.sqrt(np.mean(e[b]))) for b in bands)
        return Candidate(step, alpha, recorded, twin, {k: v.clone() for k, v in model.state_dict().items()}, per_band)

    first = scored(0)
    candidates = [first]
    for step in range(1, cfg.steps + 1):
        if rx is None:
            i = rng.integers(len(tx), size=cfg.batch)
            xb, yb = tx[i], yt[i]
        else:
            n_twin = min(cfg.batch - 1, max(1, round(cfg.batch * cfg.rehearsal_share)))
            i, j = rng.integers(len(tx), size=cfg.batch - n_twin), rng.integers(len(rx), size=n_twin)
            xb, yb = np.concatenate([tx[i], rx[j]]), torch.cat([yt[i], ry[j]])
        if cfg.shift_m > 0 or cfg.bend > 0 or cfg.snow:  # half the recorded frames bent into curves, seen from beside
            m = (len(i) + 1) // 2                         # and turned (their labels moved with them), and snowed
            xb, yb = xb.copy(), yb.clone()
            if cfg.bend > 0:
                xb[:m], moved = bent_views(xb[:m], yb[:m].numpy(), rng.uniform(-cfg.bend, cfg.bend, m))
                yb[:m] = torch.as_tensor(moved)
            if cfg.shift_m > 0:  # and half the rehearsed twin frames (a wandering driver's, near the centre too)
                for part in (slice(0, m), slice(len(i), len(i) + (len(xb) - len(i) + 1) // 2)):
                    if part.stop > part.start:
                        xb[part], moved = _moved(xb[part], yb[part].numpy(), rng, cfg)
                        yb[part] = torch.as_tensor(moved)
            if cfg.snow:  # after any move: the snow lies on the road as seen
                xb[:m] = _snowed(xb[:m], rng, cfg.snow)
        loss = loss_fn(model, _augment(to_tensor(xb), gen), yb)
        if cfg.l2sp > 0:
            loss = loss + cfg.l2sp * sum(((p - p0) ** 2).sum() for p, p0 in zip(params, start_params))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == cfg.steps:
            candidates.append(now := scored(step))
            twin = f", twin check {now.twin * 100:.2f} cm" if cx is not None else ""
            say(f"  step {step}/{cfg.steps}: loss {loss.item():.3f}, held-out label error {now.recorded * 100:.2f} cm{twin}")
    # WiSE-FT (Wortsman et al. 2022): the best checkpoint's weights interpolated toward the start, which
    # gives back what the twin lost for a part of what the reality gained
    best = min(candidates, key=lambda c: c.recorded)
    if cx is not None and best.step > 0:
        for alpha in INTERPOLATION:
            model.load_state_dict(interpolate(first.state, best.state, alpha))
            candidates.append(scored(best.step, alpha))
    kept = min((c for c in candidates if c.within(first, cfg.twin_tolerance)), key=lambda c: c.recorded)  # step 0 always is within
    model.load_state_dict(kept.state)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out)
    report = {"weights": str(out), "labels": c, "frames_labelled": int(len(labels)), "train_frames": int(len(tx)),
              "held_out_frames": held_out_recorded,
              "held_out_moved_frames": int(len(vx) - held_out_recorded),  # moved and/or snowed copies
              "held_out_label_error_m": {"before": first.recorded, "after": kept.recorded},
              "twin_check_error_m": {"before": first.twin, "after": kept.twin} if cx is not None else None,
              "twin_check_bands_m": {"before": list(first.bands), "after": list(kept.bands),
                                     "abs_c2_edges": curvature_edges(cy)} if cx is not None else None,
              "kept": {"step": kept.step, "alpha": kept.alpha},
              "history": [(k.step, k.alpha, k.recorded, k.twin if cx is not None else None, list(k.bands)) for k in candidates],
              "minutes": round(sum(d.duration_s for d in ds.drives) / 60, 2),
              "wall_s": round(time.time() - t0, 1), "config": asdict(cfg)}
    out.with_name(out.stem + ".report.json").write_text(json.dumps(report, indent=1))
    return report


def format_tune(r: dict) -> str:
    c = r["labels"]
    h = r["held_out_label_error_m"]
    cam = r["config"].get("camera_calibration")
    cal = f" --camera-calibration {cam}" if cam else ""
    lines = [f"fine-tuned the centreline DCNN on {r['minutes']:.1f} min of frames -> {r['weights']}",
             f"  frames looked at {c['frames']}: labelled {c['labelled']} by the labeller, {c['carried']} carried by "
             f"odometry, rejected {sum(c['rejected'].values())} {c['rejected'] or ''}",
             f"  the labeller refused: {c['refused'] or 'none'}",
             f"  held-out self-label error (lateral offset at 0, 0.5, 1 m): {h['before'] * 100:.2f} -> {h['after'] * 100:.2f} cm "
             f"({r['held_out_frames']} frames), {r['wall_s']:.0f} s",
             *([f"  twin check frames: {t['before'] * 100:.2f} -> {t['after'] * 100:.2f} cm (kept: step {r['kept']['step']}, "
                f"{r['kept']['alpha']:.2f} of the way from the start weights)"] if (t := r.get("twin_check_error_m")) else []),
             *(["  by road curvature (|c2| bands, straightest first): "
                + ", ".join(f"{a * 100:.2f} -> {b * 100:.2f}" for a, b in zip(t["before"], t["after"])) + " cm"]
               if (t := r.get("twin_check_bands_m")) else []),
             f"  use it: snowlane hil car --centerline-weights {r['weights']}{cal} ...   "
             f"(score it against an emulated reality: scripts/perception_transfer.py)"]
    return "\n".join(lines)
