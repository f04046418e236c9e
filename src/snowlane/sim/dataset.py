"""``snowlane perception dataset``: the perception pre-training set (paper: 1000 snowy + 1000 sunny
images), rendered by the twin (so it lives in ``sim/``; ``perception/`` trains on the folder it writes).

Each sample is a camera frame from the twin, its clean twin (the same frame without snowfall
and haze: the desnowing target), the ground-truth centreline cubic c0..c3 in the vehicle frame
(fitted to the lane centre = the average of the left and right boundaries) and how it was made.
Splits are by town and seed, so test images come from a town the networks never saw:
train = maple, birch and seeded random towns; validation = cedar; test = alder.

Layout: ``images/<split>/<id>_snowy.png``, ``images/<split>/<id>_clean.png``, ``labels.csv``
(one row per sample) and ``config.json`` (this generator's config). PNG keeps the desnowing
targets lossless.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from snowlane.agents.classical import Stanley
from snowlane.seeds import DATASET_SEED_BASE
from snowlane.sim.env import LaneKeepingEnv

SPLITS = {"train": ["maple", "birch", "random"], "val": ["cedar"], "test": ["alder"]}
SPLIT_SHARE = {"train": 0.7, "val": 0.15, "test": 0.15}
COLUMNS = ["id", "split", "snowy", "clean", "c0", "c1", "c2", "c3", "d", "phi", "town", "seed", "step",
           "snow", "hidden_markers", "hidden_in_view", "friction", "lighting"]


@dataclass(frozen=True)
class DatasetConfig:
    """Arguments of ``snowlane perception dataset``."""

    out: str = "runs/perception/dataset"
    """Output folder."""
    snowy: int = 1000
    """Snowy samples (light or heavy snow), as in the paper."""
    sunny: int = 1000
    """Sunny samples (no snow), as in the paper."""
    size: int = 128
    """Image side (px)."""
    every: int = 6
    """Keep every n-th control step of an episode."""
    per_episode: int = 10
    """Samples taken from one episode before the next one starts."""
    lookahead_m: float = 1.5
    """Span of the ground-truth cubic fit (m)."""
    max_offset_m: float = 0.12
    """The driver tracks a lateral offset that wanders within +-this (m): the networks must see the
    car far off the centreline, where a controller needs them most."""
    seed: int = 0
    """Generator seed (episode seeds per split derive from it)."""
    view_shift_m: float = 0.0
    """Each sample rendered from a camera up to this far (m) beside the car as it drives, its labels at that pose
    (0: off). The driver keeps the car nearly parallel to the road; a net that never sees a heading error or a
    larger offset reads them short."""
    view_yaw_rad: float = 0.0
    """Each sample's camera turned by up to this (rad) from the car's heading (0: off)."""

    def validate(self) -> None:
        if self.snowy < 0 or self.sunny < 0 or self.snowy + self.sunny == 0:
            raise ValueError("need a positive number of snowy + sunny samples")
        if self.size < 16 or self.every < 1 or self.per_episode < 1:
            raise ValueError("size must be >= 16 and every, per_episode >= 1")
        if not (0 <= self.view_shift_m <= 0.2 and 0 <= self.view_yaw_rad <= 0.4):
            raise ValueError(f"view_shift_m must be in [0, 0.2] m and view_yaw_rad in [0, 0.4] rad, "
                             f"not {self.view_shift_m} and {self.view_yaw_rad}")


def generate(cfg: DatasetConfig, progress: bool = True) -> dict:
    cfg.validate()
    out = Path(cfg.out)
    rng = np.random.default_rng(cfg.seed)
    rows = []
    plan = []
    for weather, total in (("snowy", cfg.snowy), ("sunny", cfg.sunny)):
        for split, share in SPLIT_SHARE.items():
            plan.append((weather, split, int(round(total * share))))
    bar = None
    if progress:

        bar = tqdm(total=sum(n for *_, n in plan), desc="dataset", unit="img")
    episode = 0
    for weather, split, n in plan:
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        made = 0
        while made < n:
            towns = SPLITS[split]
            town = towns[int(rng.integers(len(towns)))]
            if town == "random":
                town = f"random:{int(rng.integers(1000))}"
            snow = "none" if weather == "sunny" else ("light", "heavy")[int(rng.integers(2))]
            hidden = 0 if weather == "sunny" else int(rng.integers(3))
            friction = float(rng.uniform(0.4, 0.9))
            lighting = float(rng.uniform(0.75, 1.2))  # scene brightness gain, same for both frames of a pair
            seed = DATASET_SEED_BASE[split] + cfg.seed * 100_000 + episode
            episode += 1
            env = LaneKeepingEnv(observation="state", town=town, snow=snow, hidden_markers=hidden, friction=friction,
                                 width=cfg.size, height=cfg.size, max_episode_s=40.0)
            made += _episode(env, seed, rng, cfg, split, weather, lighting, rows, out, min(cfg.per_episode, n - made))
            env.close()
            if bar is not None:
                bar.n = len(rows)
                bar.refresh()
    if bar is not None:
        bar.close()
    with open(out / "labels.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    (out / "config.json").write_text(json.dumps({"generator": dataclasses.asdict(cfg), "splits": SPLITS,
                                                 "columns": COLUMNS}, indent=2))
    counts = {}
    for r in rows:
        key = f"{r['split']}/{'sunny' if r['snow'] == 'none' else 'snowy'}"
        counts[key] = counts.get(key, 0) + 1
    return {"out": str(out), "samples": len(rows), "counts": counts}


def rehearsal_frames(n: int, size: int, seed: int = 0, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` labelled twin frames rendered in memory, drawn as the training split is (its towns, snow levels,
    hidden markers, a wandering driver): what fine-tuning on another reality's frames rehearses so the
    network does not forget the twin. Returns (frames (n, size, size, 3) uint8, c0..c3 (n, 4))."""
    cfg = DatasetConfig(size=size, seed=seed)
    rng = np.random.default_rng(seed + 4_242)
    rows: list = []
    episode = 0
    while len(rows) < n:
        towns = SPLITS["train"]
        town = towns[int(rng.integers(len(towns)))]
        if town == "random":
            town = f"random:{int(rng.integers(1000))}"
        snow = ("none", "light", "heavy")[int(rng.integers(3))]
        hidden = 0 if snow == "none" else int(rng.integers(3))
        env = LaneKeepingEnv(observation="state", town=town, snow=snow, hidden_markers=hidden,
                             friction=float(rng.uniform(0.4, 0.9)), width=size, height=size, max_episode_s=40.0)
        lighting = float(rng.uniform(0.75, 1.2))
        _episode(env, DATASET_SEED_BASE["train"] + 90_000 + seed * 1_000 + episode, rng, cfg, "train", "", lighting,
                 rows, None, min(cfg.per_episode, n - len(rows)))
        env.close()
        episode += 1
        if progress:
            progress(f"  rehearsal frames {len(rows)}/{n}")
    return np.stack([r["snowy"] for r in rows]), np.stack([r["coef"] for r in rows])


def _view_pose(x: float, y: float, yaw: float, rng, cfg: DatasetConfig) -> tuple[float, float, float] | None:
    """The camera's pose for a sample: the car's, moved sideways and turned by a draw within the config's limits
    (None: the car's own, and nothing drawn, when both are 0)."""
    if cfg.view_shift_m <= 0 and cfg.view_yaw_rad <= 0:
        return None
    dy = float(rng.uniform(-cfg.view_shift_m, cfg.view_shift_m))
    dyaw = float(rng.uniform(-cfg.view_yaw_rad, cfg.view_yaw_rad))
    return x - dy * math.sin(yaw), y + dy * math.cos(yaw), yaw + dyaw


def _frame(env, pose, snowy: bool) -> np.ndarray:
    """The camera frame now, from the car (``pose`` None) or from another pose (the plain twin's camera)."""
    return env.camera_image(snowy=snowy) if pose is None else env.twin_frame(*pose, snowy=snowy)


def _hidden_in_view(env, lookahead_m: float) -> int:
    """How many hidden marker stretches overlap the look-ahead [s, s + lookahead_m] now."""
    s = env.proj.progress_m
    return sum(1 for h in env.hidden if h["s0"] < s + lookahead_m and h["s1"] > s)


def _episode(env, seed, rng, cfg, split, weather, lighting, rows, out, want) -> int:
    """Drive Stanley along a wandering lateral offset, with random steering perturbations, and sample.

    Frames are kept every ``cfg.every`` steps, and every 2nd step while a hidden marker stretch is
    in view (such stretches are short, and they are what the 'markers hidden' test measures).
    """
    obs, _ = env.reset(seed=seed)
    ctrl = Stanley()
    made = t = 0
    wobble = 0.0
    offset = float(rng.uniform(-cfg.max_offset_m, cfg.max_offset_m))
    while made < want:
        wobble = 0.9 * wobble + float(rng.normal(0, 0.08))
        if rng.random() < 1 / 60:  # a new target offset every ~2 s
            offset = float(rng.uniform(-cfg.max_offset_m, cfg.max_offset_m))
        shifted = obs.copy()
        shifted[0] -= offset  # the cubic moved by the offset: Stanley tracks a line beside the centre
        shifted[3] += offset
        a = ctrl(shifted)
        a[0] = np.clip(a[0] + wobble, -1, 1)
        obs, _, term, trunc, info = env.step(a)
        t += 1
        if term or trunc:
            break
        env.road_texture()  # lays the snow and hides markers, so env.hidden is known
        in_view = _hidden_in_view(env, cfg.lookahead_m)
        if t % (2 if in_view else cfg.every):
            continue
        st = env.state
        pose = _view_pose(st.x, st.y, st.yaw, rng, cfg)
        coef = env.route.centerline_coefficients(*(pose or (st.x, st.y, st.yaw)), env.proj.index, cfg.lookahead_m)
        clean, snowy = _frame(env, pose, snowy=False), _frame(env, pose, snowy=True)
        if pose is not None:  # d and phi of the camera's pose, not the car's
            moved = env.route.project(*pose, hint=env.proj.index)
            info = {**info, "lateral_error_m": moved.lateral_m, "heading_error_rad": moved.heading_rad}
        clean, snowy = (np.clip(im.astype(np.float32) * lighting, 0, 255).astype(np.uint8) for im in (clean, snowy))
        if out is None:  # in memory (rehearsal frames)
            rows.append({"snowy": snowy, "coef": np.asarray(coef, np.float32)})
            made += 1
            continue
        sid = f"{split}_{seed}_{t:05d}"
        names = {}
        for kind, im in (("snowy", snowy), ("clean", clean)):
            rel = f"images/{split}/{sid}_{kind}.png"
            cv2.imwrite(str(out / rel), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
            names[kind] = rel
        rows.append({"id": sid, "split": split, "snowy": names["snowy"], "clean": names["clean"],
                     **{f"c{i}": f"{c:.6f}" for i, c in enumerate(coef)},
                     "d": f"{info['lateral_error_m']:.6f}", "phi": f"{info['heading_error_rad']:.6f}",
                     "town": info["town"], "seed": seed, "step": t, "snow": env.config.snow,
                     "hidden_markers": env.snow_cfg.hidden_markers, "hidden_in_view": in_view, "friction": f"{env.config.friction:.3f}",
                     "lighting": f"{lighting:.3f}"})
        made += 1
    return made
