"""``snowlane review PATH``: open a recording in the rerun viewer (an MCAP dataset is converted first)."""

from __future__ import annotations

import ipaddress
import socket
import subprocess
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr

from snowlane.contract.camera import CameraConfig, cubic_pixels
from snowlane.logs.reader import read_session, read_truth, session_file, truth_path
from snowlane.logs.rerun_log import RerunRecorder, rerun_cli


def mcap_to_rrd(path: str | Path, out: str | Path | None = None) -> Path:
    """Convert a session's MCAP dataset into an ``.rrd`` (camera, path, series, events)."""
    s = read_session(path)
    truth = read_truth(path) if truth_path(path).exists() else {}  # a twin's recording: show what was applied
    out = Path(out) if out else Path(path).with_suffix(".review.rrd")
    with RerunRecorder(out) as rec:
        for ep in s.episodes:
            # the perceived centreline as the twin's camera sees it (the frame geometry perception works in)
            cam = CameraConfig(width=ep.frames.shape[2], height=ep.frames.shape[1]) if ep.frames is not None else None
            for i in range(len(ep)):
                terms = {k: v[i] for k, v in ep.reward_terms.items()}
                latency = None if ep.latency_ms is None or not np.isfinite(ep.latency_ms[i]) else float(ep.latency_ms[i])
                rec.log_step(int(ep.step[i]), float(ep.time_s[i]),
                             image=ep.frames[i] if ep.frames is not None else None,
                             lane={"d_perceived": ep.inputs[i, 0], "phi_perceived": ep.inputs[i, 1],
                                   "v_estimated": ep.inputs[i, 2]},
                             command=ep.cmd_sent[i], applied=truth.get(int(ep.step[i]), {}).get("applied"),
                             rewards=terms,
                             centerline_perceived_px=None if cam is None else cubic_pixels(cam, ep.inputs[i, 3:7]),
                             latency_ms=latency,
                             confidence=None if ep.confidence is None else float(ep.confidence[i]))
                if i == 0:  # the episode's whole odometry path once, from its first step (it is known: a file)
                    rec.rec.log("map/odometry", _points(ep.odom[:, :2]))
                rec.rec.log("map/odometry_car", rr.Points2D([ep.odom[i, :2] * np.array([100.0, -100.0])], radii=3.0,
                                                            colors=[(230, 30, 30)]))
        steps_of = {e.index: (e.time_s, e.step) for e in s.episodes if len(e)}
        for ev in s.events:  # episode starts and ends with their reasons, failsafe and watchdog trips, drops
            data = {k: v for k, v in ev.items() if k not in ("kind", "t", "episode")}
            t = float(ev.get("t") or 0.0)
            rec.log_event(str(ev.get("kind", "?")), t, step=_step_at(steps_of, ev.get("episode"), t), **data)
    return out


def _step_at(steps_of: dict, episode, t: float) -> int:
    """The recorded step nearest sim time ``t`` in ``episode`` (any episode's, where it has none recorded)."""
    if not steps_of:
        return 0
    times, steps = steps_of[episode] if episode in steps_of else (
        np.concatenate([v[0] for v in steps_of.values()]), np.concatenate([v[1] for v in steps_of.values()]))
    return int(steps[int(np.argmin(np.abs(times - t)))])


def _points(xy: np.ndarray):

    return rr.LineStrips2D([xy * np.array([100.0, -100.0])], colors=[(230, 30, 30)], radii=1.0)  # 1 px per cm


LOOPBACK = ("127.0.0.1", "localhost", "::1")
WEB_PORT, GRPC_PORT = 9090, 9876
"""rerun's default ports: the web viewer's page (HTTP) and the recording it streams (gRPC)."""


@dataclass(frozen=True)
class Viewer:
    rrd: Path
    """The recording shown (a converted ``.review.rrd`` for an MCAP dataset)."""
    command: list[str]
    url: str | None
    """The page to open (web viewer only)."""
    shared: bool
    """Whether the web viewer listens beyond this machine."""


def viewer_url(bind: str, web_port: int = WEB_PORT, grpc_port: int = GRPC_PORT) -> str:
    """The web viewer's page with its recording stream, as a browser on this machine (loopback) or on the
    network (any other address: this host's name for the wildcard addresses) opens it."""
    host = "127.0.0.1" if bind in LOOPBACK else socket.gethostname() if bind in ("0.0.0.0", "::") else bind
    host = f"[{host}]" if ":" in host else host
    stream = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return f"http://{host}:{web_port}?url={stream}"


def review(path: str | Path, web: bool = False, open_viewer: bool = True, bind: str = "127.0.0.1",
           web_port: int = WEB_PORT, grpc_port: int = GRPC_PORT, announce=None) -> Viewer:
    """The recording to show and the viewer command; runs the viewer unless ``open_viewer`` is False. The web viewer
    listens on ``bind`` only (loopback by default: a recording is private); ``announce(viewer)`` is called
    before the viewer starts (the CLI prints the URL there)."""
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
    for name, port in (("web port", web_port), ("port", grpc_port)):
        if not 1 <= port <= 65535:
            raise ValueError(f"{name} must be in [1, 65535], got {port}")
    exe = rerun_cli()
    if web:
        try:
            ipaddress.ip_address(bind)
        except ValueError:
            if bind != "localhost":
                raise ValueError(f"bind must be an IP address (127.0.0.1, 0.0.0.0, ::, ...), got {bind!r}") from None
        cmd = [exe, "--web-viewer", "--bind", "127.0.0.1" if bind == "localhost" else bind, "--port", str(grpc_port),
               "--web-viewer-port", str(web_port), str(rrd)]
        viewer = Viewer(rrd, cmd, viewer_url(bind, web_port, grpc_port), bind not in LOOPBACK)
    else:
        viewer = Viewer(rrd, [exe, str(rrd)], None, False)
    if announce is not None:
        announce(viewer)
    if open_viewer:
        subprocess.run(viewer.command, check=False)
    return viewer
