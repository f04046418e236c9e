"""rerun ``.rrd`` recordings of sessions and evaluation episodes, with a default blueprint.

Entities: ``camera/image`` with ``camera/centerline_true`` and ``camera/centerline_perceived``
drawn over it, ``camera/desnowed`` and ``camera/attention`` when the pipeline has them;
``map/town`` (the road texture), ``map/route``, ``map/path`` and ``map/car``; time series
under ``series/`` (d, phi, v, steering and throttle commanded vs applied, reward terms,
latency, T265 confidence) with each event as a marker point in the plots (``series/events``). Timelines: ``step``, ``sim_time``, ``wall_time``.

The stream batches for at most 0.25 s (``ChunkBatcherConfig(flush_tick=0.25 s)``) and is flushed
every second: with rerun's default batcher (flushed by size) a killed writer can leave only the
image rows on disk, and ``LOW_LATENCY()`` writes one chunk per row, whose per-chunk overhead made
a 60 s HIL recording 104 MB for 22 MB of data.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

MAP_SCALE = 0.25  # map image pixels per texture pixel


EVENT_MARKERS = "series/events"
"""Events as points in the plots (value 0, on the plot's time axis): ``episode`` for starts and ends, ``warning``
for departures, failsafe and watchdog trips, drops and faults."""
MARKER_STYLE = {"warning": ((230, 30, 30), "cross"), "episode": ((90, 90, 90), "diamond"),
                "other": ((40, 90, 230), "circle")}
LANE_REWARDS = ("progress", "lateral", "heading", "edge")
"""The reward terms of keeping the lane; the others (smoothness, throttle, slip, standstill, failure and any a
task adds) share the second reward plot, so neither legend is cut off in a small window."""


def _series(origin: str, names: tuple[str, ...], title: str, events: bool = True) -> rrb.TimeSeriesView:
    """One plot of the series under ``origin`` named ``names`` (one unit per plot), with the event markers."""
    contents = [f"+ $origin/{n}" for n in names] + ([f"+ /{EVENT_MARKERS}/**"] if events else [])
    return rrb.TimeSeriesView(origin=origin, name=title, contents=contents)


def blueprint() -> rrb.Blueprint:
    camera = ("image", "attention_overlay", "centerline_true", "centerline_perceived")
    other_rewards = ["+ $origin/**", *(f"- $origin/{n}" for n in LANE_REWARDS), f"+ /{EVENT_MARKERS}/**"]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="camera", name="camera", contents=[f"+ $origin/{n}" for n in camera]),
                         rrb.Horizontal(rrb.Spatial2DView(origin="camera/desnowed", name="desnowed"),
                                        rrb.Spatial2DView(origin="camera/attention", name="attention"))),
            rrb.Vertical(rrb.Spatial2DView(origin="map", name="top-down"),
                         rrb.TextLogView(origin="events", name="events"), row_shares=[3, 1]),
            rrb.Vertical(_series("series/lane", ("d", "d_perceived"), "d (m)"),
                         _series("series/lane", ("phi", "phi_perceived"), "phi (rad)"),
                         _series("series/lane", ("v", "v_estimated"), "v (m/s)"),
                         _series("series/command", ("**",), "steering, throttle (-1..1)"), row_shares=[2, 2, 2, 3]),
            rrb.Vertical(_series("series/reward", LANE_REWARDS, "reward: lane"),
                         rrb.TimeSeriesView(origin="series/reward", name="reward: driving", contents=other_rewards),
                         _series("series/system", ("latency_ms",), "camera to command (ms)", events=False),
                         _series("series/system", ("t265_confidence",), "T265 confidence (0-3)", events=False),
                         row_shares=[3, 3, 2, 2]),  # legends of 4-6 entries need the height
            column_shares=[3, 3, 2, 2]),
        rrb.TimePanel(timeline="sim_time", state="collapsed"),  # the twin's clock; collapsed: the scrub bar, the views get the height
        collapse_panels=True)


class RerunRecorder:
    """Writes one ``.rrd``; use as a context manager."""

    def __init__(self, path: str | Path, app: str = "snowlane", flush_every_s: float = 1.0, compact: bool = True):
        self.path = Path(path)
        self.compact = compact
        """Compact the file's chunks on a clean close (:func:`compact_rrd`: a 60 s session's ~2 000 small chunks
        become ~100, which a viewer opens in seconds); a killed writer leaves the file as written."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        batcher = rr.ChunkBatcherConfig(flush_tick=0.25, flush_num_bytes=8 * 1024 * 1024, flush_num_rows=4096)
        self.rec = rr.RecordingStream(app, batcher_config=batcher)
        self.rec.save(self.path, default_blueprint=blueprint())
        self.flush_every_s = flush_every_s
        self._last = time.monotonic()
        self.frame = None
        self.path_px: list = []
        self.last_step = 0
        self._markers: set[str] = set()

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
            self.rec = None
            if self.compact:
                compact_rrd(self.path)

    # ---------------------------------------------------------------- each episode's scene
    def _at(self, step: int, sim_time_s: float) -> None:
        r = self.rec
        r.set_time("step", sequence=step)
        r.set_time("sim_time", duration=sim_time_s)
        r.set_time("wall_time", timestamp=time.time())

    def log_scene(self, texture: np.ndarray, frame, route_xy: np.ndarray, patches=(), step: int = 0,
                  sim_time_s: float = 0.0) -> None:
        """An episode's town texture, route and ice/oil patches, on the timeline from its first ``step``: scrubbing
        to any step shows that step's episode's map (static data would keep only the last episode's)."""
        self.frame = frame
        self._at(step, sim_time_s)
        self.last_step = step  # the episode's events before its first step land here
        small = cv2.resize(texture, None, fx=MAP_SCALE, fy=MAP_SCALE, interpolation=cv2.INTER_AREA)
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        self.rec.log("map/town", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))  # each episode's snow
        self.rec.log("map/route", rr.LineStrips2D([self._px(route_xy)], colors=[(40, 90, 230)], radii=1.5))
        if patches:
            self.rec.log("map/patches", rr.Points2D([self._px(np.array([[p.x, p.y]]))[0] for p in patches],
                                                    radii=[p.radius_m / frame.texel_m * MAP_SCALE for p in patches],
                                                    colors=[(150, 60, 200)] * len(patches)))
        else:
            self.rec.log("map/patches", rr.Clear(recursive=False))
        self.rec.log("map/path", rr.Clear(recursive=False))  # the new episode's path starts empty
        self.path_px = []

    def _px(self, xy: np.ndarray) -> np.ndarray:
        return self.frame.to_pixels(np.asarray(xy, float)) * MAP_SCALE

    # ---------------------------------------------------------------- events
    WARN_EVENTS = ("departure", "collision", "stall", "failsafe", "watchdog", "drop", "fault", "twin lost", "car lost")

    def log_event(self, kind: str, sim_time_s: float, step: int | None = None, **data) -> None:
        """An event (episode start and end with its reason, departure, failsafe or watchdog trip, drops, faults) as a
        text entry on the timeline at ``step`` (default: the last step logged): ``rerun``'s events panel lists them
        and a click on one moves every view to it."""
        self._at(self.last_step if step is None else step, sim_time_s)
        reason = data.get("reason")
        detail = ", ".join(f"{k}={v}" for k, v in data.items() if k != "reason" and v is not None)
        text = kind + (f": {reason}" if reason else "") + (f" ({detail})" if detail else "")
        warn = kind in self.WARN_EVENTS or (kind == "episode_end" and reason in self.WARN_EVENTS)
        self.rec.log("events", rr.TextLog(text, level=rr.TextLogLevel.WARN if warn else rr.TextLogLevel.INFO))
        marker = "warning" if warn else "episode" if kind.startswith("episode") else "other"
        if marker not in self._markers:  # each marker series' look, once
            colour, shape = MARKER_STYLE[marker]
            self.rec.log(f"{EVENT_MARKERS}/{marker}", rr.SeriesPoints(colors=[colour], markers=[shape], marker_sizes=[5.0],
                                                                      names=[f"event: {marker}"]), static=True)
            self._markers.add(marker)
        self.rec.log(f"{EVENT_MARKERS}/{marker}", rr.Scalars(0.0))

    # ---------------------------------------------------------------- per step
    def log_step(self, step: int, sim_time_s: float, *, image: np.ndarray | None = None, pose=None,
                 lane: dict | None = None, command=None, applied=None, rewards: dict | None = None,
                 centerline_true_px: np.ndarray | None = None, centerline_perceived_px: np.ndarray | None = None,
                 desnowed: np.ndarray | None = None, attention: np.ndarray | None = None,
                 latency_ms: float | None = None, confidence: float | None = None) -> None:
        r = self.rec
        self._at(step, sim_time_s)
        self.last_step = step
        if image is not None:  # JPEG keeps a 5-minute session's .rrd in the tens of MB
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
            r.log("camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        size = image.shape[:2] if image is not None else None
        for name, px, colour in (("centerline_true", centerline_true_px, (0, 220, 0)),
                                 ("centerline_perceived", centerline_perceived_px, (255, 140, 0))):
            px = _inside(px, size)
            if px is not None and len(px) > 1:
                r.log(f"camera/{name}", rr.LineStrips2D([px], colors=[colour], radii=1.0))
        if desnowed is not None:
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(desnowed, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
            r.log("camera/desnowed", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        if attention is not None:  # colour-mapped (blue: ignored, red: attended), alone and over the camera frame
            heat = cv2.cvtColor(cv2.applyColorMap((np.clip(attention, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET),
                                cv2.COLOR_BGR2RGB)
            # at the map's own resolution (a few cells): a frame-sized copy per step was 1.3 GB in a 5-minute session's
            # viewer, more than a browser tab holds; the overlay is scaled onto the frame by its transform instead
            r.log("camera/attention", rr.Image(heat, magnification_filter="Nearest"))
            if size is not None:
                h, w = heat.shape[:2]
                r.log("camera/attention_overlay", rr.Image(heat, opacity=0.35, draw_order=1.0, magnification_filter="Linear"),
                      rr.Transform3D(scale=[size[1] / w, size[0] / h, 1.0]))
        if pose is not None and self.frame is not None:
            x, y, yaw = pose
            p = self._px(np.array([[x, y]]))[0]
            self.path_px.append(p)
            r.log("map/car", rr.Points2D([p], radii=4.0, colors=[(230, 30, 30)]))
            head = p + 12 * np.array([math.cos(yaw), -math.sin(yaw)])
            r.log("map/heading", rr.LineStrips2D([[p, head]], colors=[(230, 30, 30)], radii=1.0))
            if len(self.path_px) % 10 == 1:
                r.log("map/path", rr.LineStrips2D([np.array(self.path_px)], colors=[(230, 30, 30)], radii=1.0))
        for name, value in (lane or {}).items():
            r.log(f"series/lane/{name}", rr.Scalars(float(value)))
        if command is not None:
            r.log("series/command/steering_cmd", rr.Scalars(float(command[0])))
            r.log("series/command/throttle_cmd", rr.Scalars(float(command[1])))
        if applied is not None:
            r.log("series/command/steering_applied", rr.Scalars(float(applied[0])))
            r.log("series/command/throttle_applied", rr.Scalars(float(applied[1])))
        for name, value in (rewards or {}).items():
            r.log(f"series/reward/{name}", rr.Scalars(float(value)))
        if latency_ms is not None:
            r.log("series/system/latency_ms", rr.Scalars(float(latency_ms)))
        if confidence is not None:
            r.log("series/system/t265_confidence", rr.Scalars(float(confidence)))
        if time.monotonic() - self._last >= self.flush_every_s:
            r.flush()
            self._last = time.monotonic()


def rrd_entities(path: str | Path) -> dict[str, int]:
    """Rows per entity of an ``.rrd``, read with rerun's own reader (works without a footer too)."""

    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def rrd_steps(path: str | Path, entity: str) -> list[int | None]:
    """The ``step`` of each row of ``entity`` (None for static rows), read with rerun's own reader."""
    out: list[int | None] = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity:
            continue
        if chunk.is_static:
            out += [None] * chunk.num_rows
        else:
            out += chunk.to_record_batch().column("step").to_pylist()
    return sorted(out, key=lambda v: -1 if v is None else v)


def _inside(px: np.ndarray | None, size: tuple[int, int] | None) -> np.ndarray | None:
    """The overlay's points that fall on the image (an overlay drawn past its edges misleads)."""
    if px is None or size is None:
        return px
    px = np.asarray(px, float)
    keep = (px[:, 0] >= 0) & (px[:, 0] <= size[1] - 1) & (px[:, 1] >= 0) & (px[:, 1] <= size[0] - 1)
    return px[keep]


def rerun_cli() -> str:
    """The ``rerun`` executable that rerun-sdk installs beside this Python."""
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def compact_rrd(path: str | Path, timeout_s: float = 300.0) -> bool:
    """Rewrite ``path`` with its chunks compacted (``rerun rrd optimize``), atomically: the original stays unless
    the compacted file was written whole. True when it was replaced."""
    path = Path(path)
    tmp = path.with_name(path.name + ".compacting")
    try:
        done = subprocess.run([rerun_cli(), "rrd", "optimize", str(path), "-o", str(tmp)], capture_output=True,
                              timeout=timeout_s, check=False)
        if done.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
            return False
        with open(tmp, "rb") as f:
            if f.read(3) != b"RRF":
                return False
        os.replace(tmp, path)
        return True
    except (OSError, subprocess.TimeoutExpired):
        return False
    finally:
        tmp.unlink(missing_ok=True)
