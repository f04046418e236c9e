"""Recorded drives as data: aligned streams, transitions, sequence windows and frames.

Input is what a real JetRacer gives: ``session.mcap`` files (``snowlane record``, ``hil session
--record``, ``hil car`` on hardware). Never the truth file: :func:`load` refuses a
``*.truth.mcap`` and reads nothing else beside a recording.

Each episode of a recording becomes one or more :class:`Drive`\\ s: the T265 stream (200 Hz, its
device stamps and arrival times, tracker confidence), the camera frames (30 Hz, their stamps),
the commands as sent (with the time they took effect), the car's perceived inputs and the reward
terms it computed, all aligned by control step. A clock jump (a stamp going backwards, or
forwards by more than ``max_gap_s``) splits a drive; gaps in the T265 stream and dropped frames
are counted; a torn file, corrupt messages and steps with missing parts are skipped and reported
in the :class:`Report`, never fatal.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from snowlane.contract.observation import STATE_DIM
from snowlane.logs import messages as m
from snowlane.logs.reader import read_messages

TERMINAL_EVENTS = ("departure", "collision", "stall", "goal")
"""Episode ends that are terminal for RL (others, such as the session's end, are truncations)."""
T265_FIELDS = ("stamp", "arrival", "x", "y", "yaw", "vx", "vy", "yaw_rate", "confidence")


@dataclass
class Drive:
    """One uninterrupted stretch of driving (an episode, or part of one split at a clock jump)."""

    source: str
    """The recording it came from."""
    episode: int
    step: np.ndarray
    """(N,) control step numbers."""
    cmd_stamp: np.ndarray
    """(N,) when each command took effect at the servo/ESC input (s, the car's clock)."""
    action: np.ndarray
    """(N, 2) [steering, throttle] as sent."""
    inputs: np.ndarray
    """(N, 7) the car's perceived [d, phi, v, c0..c3] for the step's frame."""
    reward: np.ndarray
    """(N,) the sum of the reward terms the car computed."""
    has_frame: np.ndarray
    """(N,) bool: the step's camera frame arrived (False: dropped; the car did not answer it)."""
    frame_stamp: np.ndarray
    """(N,) the frame's stamp (NaN where dropped)."""
    t265: np.ndarray
    """(M, 9) T265 samples: stamp, arrival, x, y, yaw, vx, vy, yaw_rate, confidence (see :data:`T265_FIELDS`)."""
    terminal: bool
    """The drive ended in a terminal event (departure, collision, stall, goal)."""
    end_reason: str | None
    jpeg: list = field(default_factory=list, repr=False)
    """(N,) JPEG bytes of each step's frame (None where dropped)."""

    def __len__(self) -> int:
        return len(self.step)

    @property
    def duration_s(self) -> float:
        return float(self.cmd_stamp[-1] - self.cmd_stamp[0]) + self.period_s if len(self) else 0.0

    @property
    def period_s(self) -> float:
        return float(np.median(np.diff(self.cmd_stamp))) if len(self) > 1 else 1.0 / 30.0

    def frame(self, i: int) -> np.ndarray:
        """Step ``i``'s frame as RGB uint8."""
        data = self.jpeg[i]
        if data is None:
            raise ValueError(f"step {int(self.step[i])} of {self.source} has no frame (dropped)")
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def t265_at(self, stamps: np.ndarray) -> np.ndarray:
        """T265 x, y, yaw, vx, vy, yaw rate interpolated at ``stamps`` (yaw unwrapped first)."""
        t = self.t265[:, 0]
        cols = self.t265[:, 2:8].copy()
        cols[:, 2] = np.unwrap(cols[:, 2])
        return np.stack([np.interp(stamps, t, cols[:, j]) for j in range(6)], axis=-1)


@dataclass
class Report:
    """What was read, and what was skipped and why."""

    files: list[dict] = field(default_factory=list)
    """Per recording: path, car id, minutes, steps, transitions, frames, dropped frames, T265 samples,
    T265 gaps, clock jumps, torn end, skipped counts by reason, errors."""

    def add(self, **row) -> None:
        self.files.append(row)

    @property
    def minutes(self) -> float:
        return sum(f["minutes"] for f in self.files)

    def to_dict(self) -> dict:
        keys = ("steps", "transitions", "frames", "dropped_frames", "t265_samples", "t265_gaps", "clock_jumps")
        total = {k: sum(f.get(k, 0) for f in self.files) for k in keys}
        skipped: dict[str, int] = {}
        for f in self.files:
            for k, v in f["skipped"].items():
                skipped[k] = skipped.get(k, 0) + v
        return {"recordings": len(self.files), "minutes": round(self.minutes, 3), **total, "skipped": skipped,
                "files": self.files}


@dataclass
class Dataset:
    drives: list[Drive]
    report: Report
    metadata: list[dict]
    """Each recording's session metadata (town, seeds, car id): what a user knows of their drives."""
    cars: dict[str, dict] = field(default_factory=dict)
    """Each read recording's car-stack metadata by its path (policy, inputs, desnow: what the car wrote, as strings)."""

    def car_desnowed(self) -> dict[str, bool]:
        """Whether the car's pipeline desnowed its frames, for each recording that says (older ones do not)."""
        return {path: car["desnow"] == "True" for path, car in self.cars.items() if car.get("desnow") in ("True", "False")}

    @property
    def minutes(self) -> float:
        return self.report.minutes

    def require_drives(self) -> Dataset:
        """Itself, or a ValueError saying why not one drive could be read (each file's reasons)."""
        if self.drives:
            return self
        why = "; ".join(f"{f['path']}: " + ", ".join(f"{r} ({n})" for r, n in f["skipped"].items()) +
                        (f" [{f['errors'][0]}]" if f.get("errors") else "")
                        for f in self.report.to_dict()["files"]) or "no files"
        raise ValueError(f"no drive could be read from the recordings: {why}; record drives with 'snowlane record'")

    def transitions(self, min_length: int = 2) -> dict[str, np.ndarray]:
        """(s, a, r, s', terminated, truncated) over answered frames: s is the car's observation at a frame, a
        the command it sent for it, r the reward it computed, s' its observation at the next answered frame."""
        parts = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminations",
                                 "truncations", "drive", "index")}
        for n, d in enumerate(self.drives):
            idx = np.flatnonzero(d.has_frame)
            if len(idx) < min_length:
                continue
            cur, nxt = idx[:-1], idx[1:]
            parts["observations"].append(d.inputs[cur])
            parts["actions"].append(d.action[cur])
            parts["rewards"].append(d.reward[cur])
            parts["next_observations"].append(d.inputs[nxt])
            end = np.zeros(len(cur), bool)
            end[-1] = True
            parts["terminations"].append(end & d.terminal)
            parts["truncations"].append(end & (not d.terminal))
            parts["drive"].append(np.full(len(cur), n))
            parts["index"].append(cur)
        if not parts["observations"]:
            return {"observations": np.zeros((0, STATE_DIM), np.float32), "actions": np.zeros((0, 2), np.float32),
                    "rewards": np.zeros(0), "next_observations": np.zeros((0, STATE_DIM), np.float32),
                    "terminations": np.zeros(0, bool), "truncations": np.zeros(0, bool),
                    "drive": np.zeros(0, int), "index": np.zeros(0, int)}
        return {k: np.concatenate(v) for k, v in parts.items()}

    def windows(self, length: int, burn_in: int = 0, stride: int | None = None) -> dict[str, np.ndarray]:
        """Sequence windows for the recurrent agent: (W, burn_in + length, ...) arrays of consecutive answered
        steps of one drive, with ``mask`` marking real steps (a drive shorter than a window is padded)."""
        if length < 1 or burn_in < 0:
            raise ValueError(f"windows need length >= 1 and burn_in >= 0, got {length}, {burn_in}")
        total, stride = burn_in + length, stride or length
        tr = self.transitions()
        out = {k: [] for k in ("observations", "actions", "rewards", "terminations", "mask")}
        for n in np.unique(tr["drive"]):
            sel = np.flatnonzero(tr["drive"] == n)
            for start in range(0, max(len(sel) - total, 0) + 1, stride):
                rows = sel[start:start + total]
                pad = total - len(rows)
                for key, src in (("observations", "observations"), ("actions", "actions"), ("rewards", "rewards"),
                                 ("terminations", "terminations")):
                    a = tr[src][rows]
                    out[key].append(np.concatenate([a, np.zeros((pad, *a.shape[1:]), a.dtype)]))
                out["mask"].append(np.concatenate([np.ones(len(rows), bool), np.zeros(pad, bool)]))
        if not out["mask"]:
            raise ValueError("no drive long enough for one window: record more, or ask for shorter windows")
        return {k: np.stack(v) for k, v in out.items()}

    def frames(self, every: int = 1):
        """(drive, step index, RGB frame, frame stamp) for every ``every``-th frame that arrived."""
        for d in self.drives:
            for i in np.flatnonzero(d.has_frame)[::every]:
                yield d, int(i), d.frame(int(i)), float(d.frame_stamp[i])


def recordings(paths) -> list[Path]:
    """The ``session.mcap`` files under each path (a file, or a folder searched recursively), never truth files."""
    out = []
    for p in [paths] if isinstance(paths, (str, Path)) else paths:
        p = Path(p)
        if p.is_dir():
            out += sorted(q for q in p.rglob("*.mcap") if not q.name.endswith(".truth.mcap"))
        elif p.name.endswith(".truth.mcap"):
            raise ValueError(f"{p} is a ground-truth file: transfer reads only what the car recorded (session.mcap)")
        elif p.exists():
            out.append(p)
        else:
            raise ValueError(f"{p}: no such file or folder")
    if not out:
        raise ValueError(f"no recordings (*.mcap) under {', '.join(map(str, [paths] if isinstance(paths, (str, Path)) else paths))}: "
                         f"record some with 'snowlane record'")
    return out


def car_id_of(meta: dict[str, dict[str, str]]) -> str:
    s = meta.get("snowlane", {})
    if s.get("car_id"):
        return s["car_id"]
    try:
        return json.loads(s.get("node", "{}")).get("car_id", "") or meta.get("car", {}).get("car_id", "")
    except json.JSONDecodeError:
        return ""


def load(paths, car_id: str | None = None, max_gap_s: float = 0.5, frames: bool = True) -> Dataset:
    """Every recording under ``paths``. Recordings of another car than ``car_id`` (default: the first one's)
    are skipped and reported; ``frames=False`` keeps no JPEG bytes (identification needs only stamps)."""
    report, drives, metas, cars = Report(), [], [], {}
    for path in recordings(paths):
        try:
            raw = read_messages(path, {m.ODOM, m.CMD_SENT, m.INPUTS, m.REWARD, m.EVENTS, m.CAMERA})
        except ValueError as e:  # not an MCAP file at all
            report.add(path=str(path), car_id="", minutes=0.0, skipped={"unreadable file": 1}, errors=[str(e)])
            continue
        cid = car_id_of(raw.metadata)
        if car_id is None:
            car_id = cid
        if cid != car_id:
            report.add(path=str(path), car_id=cid, minutes=0.0, skipped={f"another car ({cid!r}, not {car_id!r})": 1},
                       errors=[])
            continue
        got, row = _drives(path, raw, max_gap_s, frames)
        drives += got
        metas.append(raw.metadata.get("snowlane", {}))
        cars[str(path)] = raw.metadata.get("car", {})
        report.add(path=str(path), car_id=cid, **row)
    return Dataset(drives, report, metas, cars)


def _episodes(raw):
    """Per episode: {step: {topic: [(publish_s, msg), ...]}} and its end reason."""
    per: dict[int, dict] = {}
    episode = -1
    for topic, seq, _, pub_ns, msg in raw.messages:
        if topic == m.EVENTS:
            try:
                ev = json.loads(msg.data)
            except (json.JSONDecodeError, TypeError):
                continue
            if ev.get("kind") == "episode_start":
                episode = int(ev.get("episode", episode + 1))
                per.setdefault(episode, {"steps": {}, "end": None})
            elif ev.get("kind") == "episode_end" and episode in per:
                per[episode]["end"] = ev.get("reason")
            continue
        if episode < 0:
            continue
        per[episode]["steps"].setdefault(seq, {}).setdefault(topic, []).append((pub_ns * 1e-9, msg))
    return per


def _drives(path: Path, raw, max_gap_s: float, keep_jpeg: bool) -> tuple[list[Drive], dict]:
    skipped: dict[str, int] = {}

    def skip(reason: str, n: int = 1) -> None:
        skipped[reason] = skipped.get(reason, 0) + n

    if raw.truncated:
        skip("torn end (the recording's writer died; read up to its last complete chunk)")
    for e in raw.errors:
        if not e.startswith("torn end"):
            skip(f"corrupt message on {e.split(' seq ')[0]}")
    drives, jumps, gaps, dropped, n_t265, n_frames = [], 0, 0, 0, 0, 0
    for ep, d in sorted(_episodes(raw).items()):
        rows, samples = [], []
        for seq in sorted(d["steps"]):
            r = d["steps"][seq]
            samples += [(pub, msg) for pub, msg in r.get(m.ODOM, [])]
            if m.CMD_SENT not in r or m.INPUTS not in r:
                skip("step without its command or inputs")
                continue
            cmd = r[m.CMD_SENT][-1][1]
            inputs = np.asarray(r[m.INPUTS][-1][1].data, np.float32)
            if inputs.shape != (STATE_DIM,) or not np.all(np.isfinite(inputs)):
                skip("step with malformed inputs")
                continue
            reward = float(np.sum(r[m.REWARD][-1][1].data)) if m.REWARD in r else 0.0
            cam = r.get(m.CAMERA)
            rows.append((seq, m.stamp_seconds(cmd), np.asarray(cmd.axes, np.float32)[:2], inputs, reward,
                         m.stamp_seconds(cam[-1][1]) if cam else np.nan,
                         bytes(cam[-1][1].data) if cam and keep_jpeg else None, cam is not None))
        t265 = np.array([(m.stamp_seconds(msg), pub, *m.odometry_array(msg), m.confidence_of(msg))
                         for pub, msg in samples], float).reshape(-1, len(T265_FIELDS))
        if len(t265):
            t265 = t265[np.argsort(t265[:, 0], kind="stable")]
        # split at clock jumps: command stamps must rise by about one period
        pieces, start = [], 0
        stamps = np.array([r[1] for r in rows])
        for i in range(1, len(rows)):
            dt = stamps[i] - stamps[i - 1]
            if not 0 < dt <= max_gap_s:
                jumps += 1
                pieces.append(rows[start:i])
                start = i
        pieces.append(rows[start:])
        for k, piece in enumerate(pieces):
            if len(piece) < 2:
                if piece:
                    skip("drive shorter than two steps")
                continue
            seqs, cs, act, inp, rew, fs, jp, has = zip(*piece)
            cs = np.array(cs)
            lo, hi = cs[0] - 0.5, cs[-1] + 0.5
            tw = t265[(t265[:, 0] >= lo) & (t265[:, 0] <= hi)] if len(t265) else t265
            if len(tw) < 2:
                skip("drive without T265 samples")
            gaps += int(np.sum(np.diff(tw[:, 0]) > 0.05)) if len(tw) > 1 else 0
            n_t265 += len(tw)
            has = np.array(has, bool)
            n_frames += int(has.sum())
            dropped += int((~has).sum())
            last = k == len(pieces) - 1
            drives.append(Drive(str(path), ep, np.array(seqs), cs, np.stack(act), np.stack(inp), np.array(rew), has,
                                np.array(fs), tw, last and d["end"] in TERMINAL_EVENTS, d["end"] if last else "clock jump",
                                list(jp)))
    steps = sum(len(d) for d in drives)
    transitions = sum(max(int(d.has_frame.sum()) - 1, 0) for d in drives)
    minutes = sum(d.duration_s for d in drives) / 60.0
    return drives, {"minutes": round(minutes, 3), "steps": steps, "transitions": transitions, "frames": n_frames,
                    "dropped_frames": dropped, "t265_samples": n_t265, "t265_gaps": gaps, "clock_jumps": jumps,
                    "drives": len(drives), "torn": raw.truncated, "skipped": skipped, "errors": raw.errors[:20]}


def first_minutes(drives: list[Drive], minutes: float) -> list[Drive]:
    """Each recording's drives cut after ``minutes`` of driving."""
    out, used = [], {}
    for d in drives:
        left = minutes * 60 - used.get(d.source, 0.0)
        if left < 1.0:
            continue
        if d.duration_s > left:
            n = int(left / d.period_s)
            t_end = d.cmd_stamp[min(n, len(d) - 1)]
            d = dataclasses.replace(d, step=d.step[:n], cmd_stamp=d.cmd_stamp[:n], action=d.action[:n], inputs=d.inputs[:n],
                                    reward=d.reward[:n], has_frame=d.has_frame[:n], frame_stamp=d.frame_stamp[:n],
                                    t265=d.t265[d.t265[:, 0] < t_end], jpeg=d.jpeg[:n], terminal=False,
                                    end_reason="cut")
        used[d.source] = used.get(d.source, 0.0) + d.duration_s
        out.append(d)
    return out


def info(paths) -> dict:
    """What ``snowlane data info`` prints (a ValueError when not one file is a readable recording)."""
    report = load(paths, frames=False).report.to_dict()
    if all(f["skipped"].get("unreadable file") for f in report["files"]):
        raise ValueError("not a readable recording: " + "; ".join(f"{f['path']}: {(f.get('errors') or ['?'])[0]}"
                                                                  for f in report["files"]))
    return report


def format_info(r: dict) -> str:
    lines = [f"{r['recordings']} recording(s): {r['minutes']:.2f} min, {r['transitions']} transitions, "
             f"{r['frames']} frames ({r['dropped_frames']} dropped), {r['t265_samples']} T265 samples "
             f"({r['t265_gaps']} gaps > 50 ms), {r['clock_jumps']} clock jump(s)"]
    for f in r["files"]:
        torn = "  [torn end]" if f.get("torn") else ""
        lines.append(f"  {f['path']}: car {f['car_id'] or '?'}, {f['minutes']:.2f} min, "
                     f"{f.get('transitions', 0)} transitions, {f.get('drives', 0)} drive(s){torn}")
        for reason, n in f["skipped"].items():
            lines.append(f"      skipped {n}: {reason}")
    if not r["skipped"]:
        lines.append("  nothing skipped")
    return "\n".join(lines)
