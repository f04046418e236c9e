"""``snowlane review PATH``: open a recording in the rerun viewer (an MCAP dataset is converted first)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import rerun as rr

from snowlane.logs.reader import read_session, read_truth, session_file, truth_path
from snowlane.logs.rerun_log import RerunRecorder


def mcap_to_rrd(path: str | Path, out: str | Path | None = None) -> Path:
    """Convert a session's MCAP dataset into an ``.rrd`` (camera, path, series, events)."""
    s = read_session(path)
    truth = read_truth(path) if truth_path(path).exists() else {}  # a twin's recording: show what was applied
    out = Path(out) if out else Path(path).with_suffix(".review.rrd")
    with RerunRecorder(out) as rec:
        for ep in s.episodes:
            for i in range(len(ep)):
                terms = {k: v[i] for k, v in ep.reward_terms.items()}
                rec.log_step(int(ep.step[i]), float(ep.time_s[i]),
                             image=ep.frames[i] if ep.frames is not None else None,
                             lane={"d": ep.inputs[i, 0], "phi": ep.inputs[i, 1], "v": ep.inputs[i, 2]},
                             command=ep.cmd_sent[i], applied=truth.get(int(ep.step[i]), {}).get("applied"),
                             rewards=terms)
                rec.rec.log("map/odometry", _points(ep.odom[: i + 1, :2]))
    return out


def _points(xy: np.ndarray):

    return rr.LineStrips2D([xy * np.array([100.0, -100.0])], colors=[(230, 30, 30)], radii=1.0)  # 1 px per cm


def review(path: str | Path, web: bool = False, open_viewer: bool = True) -> tuple[Path, list[str]]:
    """The ``.rrd`` to show and the viewer command; runs the viewer unless ``open_viewer`` is False."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such recording")
    if p.is_dir():  # a recording's folder: its rerun file, else its dataset
        try:
            p = session_file(p, ".rrd")
        except ValueError:
            p = session_file(p, ".mcap")
    if p.suffix == ".rrd":
        with open(p, "rb") as f:
            magic = f.read(4)
        if magic[:3] != b"RRF":  # rerun's file header (RRF2 in 0.2x-0.4x)
            raise ValueError(f"{p} is not a rerun recording ({'empty' if not magic else 'no RRF header'})")
        rrd = p
    elif p.suffix == ".mcap":
        rrd = mcap_to_rrd(p)
    else:
        raise ValueError(f"{p}: review opens .rrd recordings and .mcap datasets")
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    cmd = [exe, *(["--web-viewer"] if web else []), str(rrd)]
    if open_viewer:
        subprocess.run(cmd, check=False)
    return rrd, cmd
