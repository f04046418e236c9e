"""Reading sessions back: episodes as arrays for training, and ``snowlane logs info``.

The reader streams the file record by record, so it reads files whose writer was killed
(no summary, no footer, a torn last chunk) up to the last complete chunk and says so.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from snowlane.logs import messages as m
from snowlane.logs.recorder import truth_path


@dataclass
class Episode:
    """One episode's steps, aligned by step number (row i is the i-th recorded step)."""

    index: int
    step: np.ndarray
    time_s: np.ndarray
    wall_s: np.ndarray
    odom: np.ndarray
    """(N, 6): x, y, yaw, vx, vy, yaw rate as the car had them (the newest T265 sample of the step)."""
    cmd_sent: np.ndarray
    inputs: np.ndarray
    """(N, 7): d, phi, v, c0..c3 as perceived."""
    reward_terms: dict[str, np.ndarray]
    frames: np.ndarray | None
    """(N, H, W, 3) RGB uint8, decoded from JPEG, or None when no frames were recorded."""
    end_reason: str | None = None
    confidence: np.ndarray | None = None
    """(N,) the T265's tracker confidence (0-3) of the step's odometry."""
    latency_ms: np.ndarray | None = None
    """(N,) the car's latency: from the frame's arrival to the sending of the command that answered it, by the
    file's log times (ms; NaN: no frame)."""

    @property
    def reward(self) -> np.ndarray:
        return sum(self.reward_terms.values()) if self.reward_terms else np.zeros(len(self.step))

    def __len__(self) -> int:
        return len(self.step)


@dataclass
class Session:
    path: Path
    metadata: dict
    episodes: list[Episode]
    events: list[dict]
    counts: dict[str, int]
    truncated: bool
    """True when the file ended mid-record (its writer died); everything before is kept."""
    errors: list[str] = field(default_factory=list)


def _records(path: Path):
    """(record, error): stream every record; a torn end stops the stream with an error message."""
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                yield rec, None
        except Exception as e:  # noqa: BLE001 - McapError, EOF, zstd/struct errors of a torn chunk
            yield None, f"{type(e).__name__}: {e}"


def session_file(path: str | Path, suffix: str = ".mcap") -> Path:
    """A recording given as its file or as its folder (the folder's ``session<suffix>``, else its one
    ``*<suffix>`` that is not a truth file)."""
    p = Path(path)
    if not p.is_dir():
        return p
    if (p / f"session{suffix}").is_file():
        return p / f"session{suffix}"
    found = sorted(q for q in p.glob(f"*{suffix}") if not q.name.endswith(".truth.mcap"))
    if len(found) == 1:
        return found[0]
    raise ValueError(f"{p} is a folder with " + (f"{len(found)} {suffix} recordings: name one" if found
                                                 else f"no {suffix} recording"))


def _check(path: Path) -> None:
    if not path.exists():
        raise ValueError(f"{path}: no such recording")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: an empty file, not a recording")
    with open(path, "rb") as f:
        head = f.read(8)
    if head[:5] != b"\x89MCAP":
        raise ValueError(f"{path}: not an MCAP file (expected the MCAP magic, got {head!r})")


@dataclass
class Raw:
    """Every decoded message of a file, what could not be read, and its metadata records."""

    messages: list[tuple[str, int, int, int, object]]
    """(topic, sequence, log_time_ns, publish_time_ns, decoded message) in file order."""
    metadata: dict[str, dict[str, str]]
    """Metadata records by name ('snowlane': the session, 'car': the car stack)."""
    truncated: bool
    errors: list[str]
    """A torn end, then each message that did not decode (topic, sequence, error)."""


def read_messages(path: str | Path, topics: set[str] | None = None) -> Raw:
    """Stream a recording (its file or folder); a torn end and corrupt messages are reported in the result,
    never raised."""
    path = session_file(path)
    _check(path)
    channels, meta, out, errors = {}, {}, [], []
    truncated = False
    for rec, err in _records(path):
        if err is not None:
            truncated = True
            errors.insert(0, f"torn end: {err}")
            break
        if isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Metadata):
            meta[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None or (topics is not None and ch.topic not in topics):
                continue
            try:
                msg = m.deserialize(rec.data, m.TOPIC_TYPES[ch.topic])
            except Exception as e:  # noqa: BLE001 - a corrupt message is skipped and reported
                errors.append(f"{ch.topic} seq {rec.sequence}: {type(e).__name__}")
                continue
            out.append((ch.topic, rec.sequence, rec.log_time, rec.publish_time, msg))
    return Raw(out, meta, truncated, errors)


def read_raw(path: str | Path, topics: set[str] | None = None):
    """Messages as (topic, sequence, log_time_ns, decoded message), plus metadata, truncation, errors."""
    raw = read_messages(path, topics)
    errors = [e[len("torn end: "):] if e.startswith("torn end: ") else e for e in raw.errors]
    return ([(t, q, lt, msg) for t, q, lt, _, msg in raw.messages], raw.metadata.get("snowlane", {}),
            raw.truncated, errors)


def read_session(path: str | Path, frames: bool = True) -> Session:
    """The car-side recording as episodes of arrays (never the ground truth: see :func:`read_truth`)."""
    path = session_file(path)
    wanted = {m.ODOM, m.CMD_SENT, m.INPUTS, m.REWARD, m.EVENTS, m.CAMERA}
    msgs, meta, truncated, errors = read_raw(path, wanted)
    events, counts = [], {}
    per_episode: dict[int, dict] = {}
    episode = -1
    for topic, seq, log_ns, msg in msgs:
        counts[topic] = counts.get(topic, 0) + 1
        if topic == m.EVENTS:
            ev = json.loads(msg.data)
            events.append(ev)
            if ev.get("kind") == "episode_start":
                episode = int(ev.get("episode", episode + 1))
                per_episode.setdefault(episode, {"end": None, "steps": {}})
            elif ev.get("kind") == "episode_end" and episode in per_episode:
                per_episode[episode]["end"] = ev.get("reason")
            continue
        if episode < 0:
            continue
        row = per_episode[episode]["steps"].setdefault(seq, {"wall": log_ns * 1e-9})
        if topic == m.CAMERA:
            row["frame_t"] = log_ns * 1e-9
            if not frames:
                continue
            row["frame"] = cv2.cvtColor(cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR),
                                        cv2.COLOR_BGR2RGB)
        elif topic == m.ODOM:
            row["odom"], row["t"], row["conf"] = m.odometry_array(msg), m.stamp_seconds(msg), m.confidence_of(msg)
        elif topic == m.CMD_SENT:
            row[topic], row["cmd_t"] = np.asarray(msg.axes, np.float32), log_ns * 1e-9
        elif topic == m.INPUTS:
            row["inputs"] = np.asarray(msg.data, np.float32)
        elif topic == m.REWARD:
            row["reward"] = dict(zip(m.labels_of(msg), np.asarray(msg.data, float)))
    episodes = [_episode(k, v) for k, v in sorted(per_episode.items())]
    return Session(path, meta, [e for e in episodes if len(e)], events, counts, truncated, errors)


def _episode(index: int, d: dict) -> Episode:
    last = None  # a period in which no T265 sample arrived (a gap) keeps the car's last odometry
    for _, r in sorted(d["steps"].items()):
        if "odom" in r:
            last = r["odom"], r["t"], r["conf"]
        elif last is not None and m.CMD_SENT in r:
            r["odom"], r["t"], r["conf"] = last
    # a step counts once its odometry, commands and inputs all arrived (a torn end drops the partial one)
    rows = [r for _, r in sorted(d["steps"].items()) if {"odom", m.CMD_SENT, "inputs"} <= set(r)]
    steps = np.array(sorted(s for s, r in d["steps"].items() if r in rows), np.int64)
    col = lambda k, w: np.stack([r[k] for r in rows]) if rows else np.zeros((0, w), np.float32)  # noqa: E731
    names = list(rows[0].get("reward", {})) if rows else []
    terms = {n: np.array([r.get("reward", {}).get(n, np.nan) for r in rows]) for n in names}
    frames = np.stack([r["frame"] for r in rows]) if rows and all("frame" in r for r in rows) else None
    return Episode(index, steps, np.array([r["t"] for r in rows]), np.array([r["wall"] for r in rows]),
                   col("odom", 6), col(m.CMD_SENT, 2), col("inputs", 7), terms, frames,
                   d["end"], np.array([r["conf"] for r in rows], np.int64),
                   np.array([(r["cmd_t"] - r["frame_t"]) * 1e3 if "frame_t" in r else np.nan for r in rows]))


def read_truth(path: str | Path) -> dict[int, dict]:
    """Ground truth by step number: {'pose': [x, y, yaw, vx, vy, yaw_rate], 'lane': {...}, 'applied': [steering,
    throttle]} (evaluation and review only)."""
    msgs, _, _, _ = read_raw(truth_path(path))
    out: dict[int, dict] = {}
    for topic, seq, _, msg in msgs:
        row = out.setdefault(seq, {})
        if topic == m.TRUTH_POSE:
            row["pose"] = m.odometry_array(msg)
        elif topic == m.TRUTH_LANE:
            row["lane"] = dict(zip(m.labels_of(msg), np.asarray(msg.data, float)))
        elif topic == m.CMD_APPLIED:
            row["applied"] = np.asarray(msg.axes, np.float32)
    return out


def _truth_info(path: Path) -> dict:
    """A ground-truth file: what it holds, and the dataset it belongs to (whose episodes ``logs info`` reports)."""
    msgs, meta, truncated, errors = read_raw(path)
    topics: dict[str, int] = {}
    for topic, _, _, _ in msgs:
        topics[topic] = topics.get(topic, 0) + 1
    main = path.with_name(path.name[: -len(".truth.mcap")] + ".mcap")
    return {"path": str(path), "kind": "truth", "bytes": path.stat().st_size,
            "steps": len({q for t, q, _, _ in msgs if t == m.TRUTH_POSE}), "topics": topics, "truncated": truncated,
            "errors": errors, "metadata": {k: (v if len(v) < 200 else v[:200] + "...") for k, v in meta.items()},
            "dataset_file": str(main) if main.exists() else None}


def info(path: str | Path) -> dict:
    """What ``snowlane logs info`` prints (a recording's file or folder): per episode its steps, sim time and why
    it ended; a ground-truth file is described as one."""
    path = session_file(path)
    if Path(path).name.endswith(".truth.mcap"):
        return _truth_info(Path(path))
    s = read_session(path, frames=False)
    steps = sum(len(e) for e in s.episodes)
    duration = sum(float(e.time_s[-1] - e.time_s[0]) for e in s.episodes if len(e) > 1)
    kinds: dict[str, int] = {}
    for ev in s.events:
        kinds[ev.get("kind", "?")] = kinds.get(ev.get("kind", "?"), 0) + 1
    tp = truth_path(path)
    ends = {int(ev["episode"]): ev.get("reason") for ev in s.events
            if ev.get("kind") == "episode_end" and isinstance(ev.get("episode"), int)}
    per_episode = [{"episode": e.index, "steps": len(e),
                    "sim_time_s": round(float(e.time_s[-1] - e.time_s[0]), 3) if len(e) > 1 else 0.0,
                    "ended": ends.get(e.index) or ("torn" if s.truncated else "not recorded")} for e in s.episodes]
    return {"path": str(path), "kind": "dataset", "bytes": Path(path).stat().st_size, "episodes": len(s.episodes),
            "per_episode": per_episode, "steps": steps,
            "duration_s": round(duration, 3), "topics": s.counts, "events": kinds,
            "drops": kinds.get("drop", 0), "truncated": s.truncated, "errors": s.errors,
            "metadata": {k: (v if len(v) < 200 else v[:200] + "...") for k, v in s.metadata.items()},
            "ground_truth_file": str(tp) if tp.exists() else None}


def format_info(res: dict) -> str:
    """:func:`info` as ``snowlane logs info`` prints it."""
    torn = "  [TRUNCATED: its writer died; read up to the last complete chunk]" if res["truncated"] else ""
    if res.get("kind") == "truth":
        lines = [f"{res['path']}: the ground truth of {res['dataset_file'] or 'a dataset that is not beside it'} "
                 f"(the twin's poses, lane and applied commands; never read by the car or transfer/): {res['steps']} "
                 f"steps, {res['bytes'] / 1e6:.1f} MB" + torn]
        lines += [f"  {k:<28}{v:>8}" for k, v in res["topics"].items()]
        return "\n".join(lines + ([f"  episodes: snowlane logs info {res['dataset_file']}"] if res["dataset_file"] else []))
    lines = [f"{res['path']}: {res['episodes']} episode(s), {res['steps']} steps, {res['duration_s']:.1f} s sim time, "
             f"{res['bytes'] / 1e6:.1f} MB, drops {res['drops']}" + torn]
    lines += [f"  episode {e['episode']}: {e['steps']} steps, {e['sim_time_s']:.1f} s, ended: {e['ended']}"
              for e in res["per_episode"]]
    lines += [f"  {k:<28}{v:>8}" for k, v in res["topics"].items()]
    lines += [f"  events: {res['events']}", f"  ground truth: {res['ground_truth_file'] or 'none'}"]
    return "\n".join(lines)
