"""``snowlane hil session``: the twin and the car stack as two processes, a live status, a summary."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from snowlane.hil.car import CarNodeConfig
from snowlane.hil.faults import FaultSpec
from snowlane.hil.twin import TwinConfig
from snowlane.hil.twin_node import TwinNodeConfig

TWIN_KEYS = ("camera/image", "t265/odom", "t265/imu", "clock", "status/twin", "map")


@dataclass(frozen=True)
class SessionConfig:
    """Arguments of ``snowlane hil session`` beyond the twin's and the car's own."""

    kill: str = ""
    """Kill a process mid-session: 'car@SECONDS' or 'twin@SECONDS' (wall seconds after the twin starts stepping)."""
    port: int = 0
    """Loopback TCP port of the link (0: a free one)."""
    secure: bool = False
    """Run the link over mutual TLS with Zenoh access control (certificates made for the session; see
    snowlane.hil.security): only the car may command, only the twin may send frames, T265 and map."""

    def validate(self) -> None:
        if not 0 <= self.port < 65536:
            raise ValueError(f"port must be in 0..65535, got {self.port}")


def to_argv(obj, skip: tuple[str, ...] = ()) -> list[str]:
    """Flags that rebuild a flat config dataclass on the other side (nested ones are flattened)."""
    out = []
    for f in dataclasses.fields(obj):
        if f.name in skip:
            continue
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out += to_argv(v)
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            out.append(flag if v else "--no-" + f.name.replace("_", "-"))
        else:
            out += [flag, str(v)]
    return out


def _fault_argv(spec: FaultSpec) -> list[str]:
    """The ``--fault`` flag that rebuilds ``spec`` (only the faults it sets)."""
    parts = [f"{f.name}={getattr(spec, f.name)}" for f in dataclasses.fields(spec)
             if f.name != "key" and getattr(spec, f.name) != f.default]
    return ["--fault", f"{spec.key}:{','.join(parts) or 'drop=0'}"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """In the child, before exec: its own process group (a Ctrl-C of the terminal reaches the session only,
    which ends its children in order) and, on Linux, SIGTERM when the session process dies, even by SIGKILL."""
    os.setpgid(0, 0)
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() == 1:  # the session died before prctl took effect
            os._exit(1)


class _Child:
    """A node process whose stderr is kept (its last lines name why it failed) and optionally shown."""

    def __init__(self, name: str, argv: list[str], log: Path, show: bool):
        self.name, self.log_path = name, log
        self.log = open(log, "w")
        self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     preexec_fn=_die_with_parent)
        self.tail: list[str] = []
        self.reader = threading.Thread(target=self._read, args=(show,), daemon=True)
        self.reader.start()

    def _read(self, show: bool) -> None:
        for line in self.proc.stderr:
            self.log.write(line)
            self.log.flush()
            self.tail = (self.tail + [line.rstrip()])[-50:]
            if show and ": error: " not in line:  # its error line is the session's to report, once
                print(line, end="", file=sys.stderr, flush=True)

    def error_line(self) -> str:
        """The child's own error line ('snowlane hil car: error: ...'), else its last line."""
        self.reader.join(timeout=2.0)
        lines = [ln for ln in self.tail if ln.strip()]
        errors = [ln for ln in lines if "error:" in ln or "Error" in ln]
        return (errors or lines or [f"exit code {self.proc.returncode}, no output"])[-1]

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM (the node finishes its summary and recording), SIGKILL after ``timeout``."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        rc = self.proc.wait()
        self.reader.join(timeout=2.0)
        self.log.close()
        return rc


def run_session(twin, node, car, session: SessionConfig, faults: list[FaultSpec] = (), quiet: bool = False) -> dict:
    """Start ``snowlane hil twin`` and ``snowlane hil car``, wait for both, merge their summaries.

    Everything the children would load is checked first (bad arguments are named here, not lost in a
    child's log); a child that dies before the twin starts stepping ends the session at once with that
    child's own error line; the children never outlive the session (process group, parent-death signal,
    and SIGTERM from here on every way out, Ctrl-C included)."""
    for cfg in (twin, node, session):
        cfg.validate()
    car.preflight()
    if session.kill:
        who, _, when = session.kill.partition("@")
        try:
            kill_at = float(when)
        except ValueError:
            kill_at = -1.0
        if who not in ("car", "twin") or not (math.isfinite(kill_at) and kill_at >= 0):
            raise ValueError(f"--kill must be car@SECONDS or twin@SECONDS, got {session.kill!r}")
    port = session.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = Path(tempfile.mkdtemp(prefix="snowlane-hil-"))
    twin_json, car_json = tmp / "twin.json", tmp / "car.json"
    started = tmp / "twin.started"
    node = dataclasses.replace(node, summary=str(twin_json), car_id=car.car_id, progress=node.progress and not quiet,
                               started_file=str(started))
    car = dataclasses.replace(car, summary=str(car_json), debug_images=car.debug_images or bool(node.record),
                              lockstep=node.clock == "lockstep")
    py = [sys.executable, "-m", "snowlane.cli", "hil"]
    twin_link, car_link = ["--listen", endpoint], ["--connect", endpoint]
    if session.secure:
        from snowlane.hil.security import write_secure_setup

        setup = write_secure_setup(tmp / "tls", "127.0.0.1", port, car.car_id)
        twin_link = ["--zenoh-config", setup["configs"]["twin"]]
        car_link = ["--zenoh-config", setup["configs"]["car"]]
    twin_cmd = py + ["twin", *twin_link] + to_argv(twin) + to_argv(node)
    car_cmd = py + ["car", *car_link] + to_argv(car)
    for f in faults:
        (twin_cmd if f.key in TWIN_KEYS else car_cmd).extend(_fault_argv(f))
    t0, cpu0 = time.monotonic(), cpu_times()
    children: list[_Child] = []
    killed = None
    try:
        twin_p = _Child("twin", twin_cmd, tmp / "twin.log", show=not quiet)
        children.append(twin_p)
        car_p = _Child("car", car_cmd, tmp / "car.log", show=False)
        children.append(car_p)
        while not started.exists():  # start-up: either child may fail (a port in use, a bad file, ...)
            for c in children:
                if c.proc.poll() is not None and not started.exists():
                    raise RuntimeError(f"hil {c.name} failed to start (exit {c.proc.returncode}): {c.error_line()}")
            time.sleep(0.05)
        if session.kill:
            target = car_p if who == "car" else twin_p

            def _kill():
                nonlocal killed
                time.sleep(kill_at)  # wall seconds after the twin starts stepping (start-up time varies with load)
                if target.proc.poll() is None:
                    target.proc.send_signal(signal.SIGKILL)
                    killed = {"process": who, "after_s": time.monotonic() - t0}
            threading.Thread(target=_kill, daemon=True).start()
        limit = 300.0 + twin.duration_s * 20
        try:
            twin_p.proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            twin_p.proc.kill()
        try:
            car_p.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pass  # stop() below ends it
    finally:
        codes = {c.name: c.stop() for c in reversed(children)}
    twin_rc, car_rc = codes["twin"], codes["car"]
    twin_s = json.loads(twin_json.read_text()) if twin_json.exists() else None
    car_s = json.loads(car_json.read_text()) if car_json.exists() else None
    if twin_s is None and car_s is None:
        raise RuntimeError(f"neither process wrote a summary (twin exit {twin_rc}: {twin_p.error_line()}; "
                           f"car exit {car_rc}: {car_p.error_line()})")
    out = merge(twin_s, car_s, twin_rc, car_rc, killed, tmp)
    out["machine"] = machine_load(cpu0, cpu_times())
    return out


def cpu_times() -> list[int] | None:
    """The machine's CPU time counters (/proc/stat's first line: user nice system idle iowait irq softirq steal),
    or None where there is no /proc."""
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None


def machine_load(before: list[int] | None, after: list[int] | None) -> dict | None:
    """How busy the machine was over a session, in % of all its CPU time: ``busy`` (everything but idle and I/O
    wait) and ``steal`` (time the hypervisor gave to other guests: on a shared VM a real-time session can lose
    whole periods to it, whatever it does itself)."""
    if not before or not after or len(before) < 8 or len(after) < 8:
        return None
    d = [b - a for a, b in zip(before, after)]
    total = sum(d)
    if total <= 0:
        return None
    return {"busy_pct": round(100 * (total - d[3] - d[4]) / total, 1), "steal_pct": round(100 * d[7] / total, 1)}


def merge(twin_s, car_s, twin_rc, car_rc, killed, tmp) -> dict:
    drops: dict[str, int] = {}
    for s in (twin_s, car_s):
        for k, n in (s or {}).get("drops", {}).items():
            drops[k] = drops.get(k, 0) + n
    t = twin_s or {}
    c = car_s or {}
    return {"rmse_m": t.get("rmse_m"), "departures": t.get("departures"),
            "departures_at_junctions": t.get("departures_at_junctions"), "collisions": t.get("collisions"),
            "latency_ms": t.get("latency_ms"), "transport_ms": t.get("transport_ms"), "drops": drops,
            "watchdog_trips": c.get("watchdog_trips"), "failsafe_trips": t.get("failsafe_trips"),
            "sim_s": t.get("sim_s"), "distance_m": t.get("distance_m"), "episodes": t.get("episodes"),
            "ended": t.get("ended"), "clock": t.get("clock"), "policy": c.get("policy"),
            "compute_ms": c.get("compute_ms"), "recording": t.get("recording"), "rrd": t.get("rrd"), "killed": killed,
            "scheduling": {"twin": t.get("scheduling"), "car": c.get("scheduling")},
            "exit_codes": {"twin": twin_rc, "car": car_rc}, "logs": str(tmp), "twin": twin_s, "car": car_s}


def format_summary(s: dict) -> str:
    lat = s.get("latency_ms") or {}
    f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    lines = [f"session ended: {s.get('ended')}  ({s.get('clock')} clock, policy {s.get('policy')})",
             f"sim time {f(s.get('sim_s'))} s, distance {f(s.get('distance_m'))} m, episodes {s.get('episodes')}",
             f"lateral RMSE {f(s.get('rmse_m'))} m   departures {s.get('departures')} "
             f"({s.get('departures_at_junctions')} inside junctions)   collisions {s.get('collisions')}",
             f"camera->command latency p50 {f(lat.get('p50'))} / p95 {f(lat.get('p95'))} / p99 {f(lat.get('p99'))} ms"
             f"   (car compute p50 {f((s.get('compute_ms') or {}).get('p50'))} ms)",
             f"drops {s.get('drops') or 'none'}   watchdog trips {s.get('watchdog_trips')}   "
             f"failsafe trips {s.get('failsafe_trips')}"]
    sched = s.get("scheduling") or {}
    if any(sched.values()):
        show = lambda d: "-" if not d else (f"SCHED_FIFO {d['priority']}" if d.get("policy") == "SCHED_FIFO"  # noqa: E731
                                            else f"normal ({d.get('reason')})")
        lines.append(f"Zenoh threads: twin {show(sched.get('twin'))}, car {show(sched.get('car'))}")
    if s.get("killed"):
        lines.append(f"killed: {s['killed']}")
    if s.get("recording"):
        rrd = (s.get("twin") or {}).get("rrd") or s["recording"]
        lines.append(f"recording: {s['recording']} (+ .truth.mcap, {Path(rrd).name})")
        lines.append(f"  review: snowlane review {rrd}      summary: snowlane logs info {s['recording']}")
    return "\n".join(lines)


@dataclass(frozen=True)
class DemoConfig:
    """Arguments of ``snowlane demo``."""

    policy: str = "ar-cadpg"
    """The shipped policy the car stack runs."""
    town: str = "alder"
    """A town no policy trained in (heavy snow, two hidden markers, mu 0.5)."""
    duration_s: float = 60.0
    """Sim seconds."""
    clock: str = "lockstep"
    """'lockstep' (reproducible) or 'realtime'."""
    out: str = "runs/demo"
    """Recording folder."""
    reality: str = ""
    """Reality profile the twin plays: 'twin', 'jetracer-tatami', 'random:<seed>' or a profile file (empty: plain)."""


def run_demo(cfg: DemoConfig, quiet: bool = False) -> dict:
    """A HIL session: twin + car stack over Zenoh, T265 emulation, 80 ms actuator dead time, recorded."""

    twin = TwinConfig(town=cfg.town, duration_s=cfg.duration_s, reality=cfg.reality)
    return run_session(twin, TwinNodeConfig(clock=cfg.clock, record=cfg.out), CarNodeConfig(policy=cfg.policy),
                       SessionConfig(), quiet=quiet)
