"""``snowlane data export --minari NAME``: recordings as a Minari dataset.

Minari (the successor of D4RL) is what offline-RL users load: d3rlpy, CORL and torchrl
(``MinariExperienceReplay``) read it. Each drive becomes one episode; observations are the car's
state vector ``[d, phi, v, c0..c3]`` (the contract's bounds as the space), or with ``images`` a
dict of that vector and the camera frame resized to ``image_size``; actions the commands as sent
(steering, throttle in [-1, 1]); rewards the terms the car computed; terminations the terminal
episode ends (departure, collision, stall, goal), truncations the rest.
"""

from __future__ import annotations

import os
import warnings
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
from gymnasium import spaces

from snowlane.contract.observation import image_space, state_space
from snowlane.transfer.dataset import Dataset, load


@contextmanager
def _root(root: str | None):
    """Minari keeps datasets under $MINARI_DATASETS_PATH (default ~/.minari/datasets)."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    if root:
        Path(root).mkdir(parents=True, exist_ok=True)
        os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if root:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old


def episode_buffers(ds: Dataset, images: bool = False, image_size: int = 64) -> list:
    """One Minari ``EpisodeBuffer`` per drive (steps with a frame; the last observation closes the episode)."""
    from minari.data_collector import EpisodeBuffer

    out = []
    for d in ds.drives:
        idx = np.flatnonzero(d.has_frame)
        if len(idx) < 2:
            continue
        obs = d.inputs[idx].astype(np.float32)
        if images:
            frames = np.stack([cv2.resize(d.frame(int(i)), (image_size, image_size), interpolation=cv2.INTER_AREA)
                               for i in idx])
            obs = {"image": frames, "state": obs}
        steps = len(idx) - 1
        term = np.zeros(steps, bool)
        trunc = np.zeros(steps, bool)
        (term if d.terminal else trunc)[-1] = True
        out.append(EpisodeBuffer(id=len(out), observations=obs, actions=d.action[idx[:-1]].astype(np.float32),
                                 rewards=d.reward[idx[:-1]].astype(np.float64), terminations=term, truncations=trunc,
                                 infos={"step": d.step[idx].astype(np.int64), "stamp": d.frame_stamp[idx]}))
    return out


def export_minari(paths, name: str, root: str | None = None, images: bool = False, image_size: int = 64,
                  author: str = "snowlane") -> dict:
    """Write the recordings under ``paths`` as the Minari dataset ``name`` (under ``root``, else Minari's own)."""
    import minari

    ds = load(paths, frames=images)
    buffers = episode_buffers(ds, images, image_size)
    if not buffers:
        raise ValueError(f"no drive with two or more frames in {paths}: nothing to export")
    obs_space = image_space(image_size, image_size) if images else state_space()
    if images:  # the dict of the contract, with the state's bounds (Minari checks every observation against it)
        obs_space = spaces.Dict({"image": obs_space["image"], "state": state_space()})
    act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    with _root(root):
        if name in minari.list_local_datasets():
            raise ValueError(f"a Minari dataset {name!r} exists already; delete it (minari.delete_dataset) or pick "
                             f"another name")
        with warnings.catch_warnings():  # no env spec, permalink or e-mail: recordings of a car have none
            warnings.simplefilter("ignore", UserWarning)
            dataset = minari.create_dataset_from_buffers(
                name, buffers, observation_space=obs_space, action_space=act_space, algorithm_name="snowlane record",
                author=author, description=f"snowlane recordings ({ds.minutes:.1f} min) of a JetRacer: observations "
                                           f"[d, phi, v, c0..c3]{' + camera' if images else ''}, actions [steering, throttle]",
                data_format="hdf5")
        path = str(Path(dataset.spec.data_path).parent)
    return {"name": name, "path": path, "episodes": len(buffers), "steps": int(sum(len(b.actions) for b in buffers)),
            "minutes": round(ds.minutes, 3), "images": images, "skipped": ds.report.to_dict()["skipped"]}
