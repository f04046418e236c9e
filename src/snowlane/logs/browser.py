"""Rerun's web viewer in a headless Chromium: what a person who opens ``snowlane review --web``'s URL sees,
read back from the viewer itself (``snowlane bench viewer``; ``tests/test_browser.py``).

The page is driven with Playwright (the ``dev`` extra) on a Chromium that is already installed: the system's
(``chromium``, ``chromium-headless-shell``, ``google-chrome``), ``$SNOWLANE_CHROMIUM``, or Playwright's own
download where ``playwright install chromium`` was run. Nothing is downloaded here.

What the viewer shows is read from the page's own handle (``window._handle.viewer_state()``, the viewer's
``GetViewerStateResponse`` protobuf): the open recording, each timeline's loaded range, the active timeline and
the views of the blueprint with their names and origins. A run reports how long until the page answered, until
the recording was open and until its last step was loaded: the wait a person has before they can scrub.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rerun.chunk import RrdReader

CHROMIUM_NAMES = ("chromium", "chromium-browser", "chromium-headless-shell", "google-chrome", "google-chrome-stable")
CHROMIUM_ARGS = ("--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
"""WebGL on the CPU (SwiftShader) where the machine has no GPU: rerun's viewer draws with WebGL 2."""


# ---------------------------------------------------------------- which browser
def find_chromium() -> str | None:
    """The Chromium to drive: ``$SNOWLANE_CHROMIUM``, else one on ``PATH``, else Playwright's download; None if
    there is none (or Playwright itself is missing)."""
    env = os.environ.get("SNOWLANE_CHROMIUM", "")
    if env:
        return env if Path(env).is_file() else None
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    with sync_playwright() as p:
        bundled = p.chromium.executable_path
    return bundled if bundled and Path(bundled).is_file() else None


def browser_missing() -> str | None:
    """Why no page can be driven here (None: it can)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Playwright is not installed (pip install playwright; it is in the 'dev' extra)"
    if find_chromium() is None:
        env = os.environ.get("SNOWLANE_CHROMIUM", "")
        if env:
            return f"SNOWLANE_CHROMIUM={env} is not a file"
        return ("no Chromium found: install one (Debian: apt install chromium-headless-shell), set "
                "SNOWLANE_CHROMIUM, or run 'playwright install chromium'")
    return None


# ---------------------------------------------------------------- the viewer's state, decoded
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf):
            raise ValueError("truncated varint")
        byte = buf[i]
        i += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, i


def _fields(buf: bytes) -> list[tuple[int, int | bytes]]:
    """A protobuf message's (field number, value) pairs: ints for varints, bytes for length-delimited fields."""
    out: list[tuple[int, int | bytes]] = []
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 2:
            n, i = _varint(buf, i)
            if i + n > len(buf):
                raise ValueError(f"field {number}: {n} bytes past the end of the message")
            value, i = buf[i:i + n], i + n
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            value, i = int.from_bytes(buf[i:i + size], "little"), i + size
        else:
            raise ValueError(f"field {number}: unsupported wire type {wire}")
        out.append((number, value))
    return out


def _get(buf: bytes, number: int, default=None):
    for n, v in _fields(buf):
        if n == number:
            return v
    return default


def _text(value) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else ""


@dataclass(frozen=True)
class ViewerState:
    """What the viewer has open and how it lays it out."""

    location: str
    """Where the viewer is: ``about:recording?app_id=...&recording_id=...`` once a recording is open (before
    that its welcome page's catalog)."""
    timelines: dict[str, tuple[int, int]]
    """Each timeline's loaded range (integer steps, or nanoseconds for time timelines)."""
    active_timeline: str
    views: list[tuple[str, str, str]]
    """(view class, name, origin) of each view of the blueprint, e.g. ('TimeSeries', 'd (m)', '/series/lane')."""

    @property
    def recording_open(self) -> bool:
        return self.location.startswith("about:recording")


def parse_viewer_state(buf: bytes) -> ViewerState:
    """Decode the web handle's ``viewer_state()`` bytes (rerun 0.46's ``GetViewerStateResponse``: 1 location,
    3 the active recording with its timelines (2) and active timeline (3), 5 the blueprint's views)."""
    buf = bytes(buf)
    location = ""
    timelines: dict[str, tuple[int, int]] = {}
    active = ""
    views: list[tuple[str, str, str]] = []
    for number, value in _fields(buf):
        if number == 1:
            location = _text(value)
        elif number == 3 and isinstance(value, bytes):
            for sub, v in _fields(value):
                if sub == 2 and isinstance(v, bytes):  # a timeline: name, type, loaded range
                    name = _text(_get(_get(v, 1, b""), 1, b""))
                    span = _get(v, 3, b"")
                    timelines[name] = (int(_get(span, 1, 0)), int(_get(span, 2, 0)))
                elif sub == 3 and isinstance(v, bytes):
                    active = _text(_get(_get(v, 1, b""), 1, b""))
        elif number == 5 and isinstance(value, bytes):
            views.append((_text(_get(value, 2, b"")), _text(_get(value, 3, b"")), _text(_get(value, 4, b""))))
    return ViewerState(location, timelines, active, views)


# ---------------------------------------------------------------- a recording in the browser
def rrd_summary(path: str | Path) -> dict:
    """Chunks, size and last ``step`` of an ``.rrd`` (rerun's own reader)."""
    chunks = 0
    last = 0
    for chunk in RrdReader(path).stream():
        chunks += 1
        if not chunk.is_static:
            batch = chunk.to_record_batch()
            if "step" in batch.schema.names:
                steps = [s for s in batch.column("step").to_pylist() if s is not None]
                last = max([last, *steps])
    return {"chunks": chunks, "size_mib": round(Path(path).stat().st_size / 2**20, 2), "last_step": last}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the rerun web viewer exited with {proc.returncode} before serving its page")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(f"the rerun web viewer did not serve its page on port {port} within {timeout_s:.0f} s")


@dataclass
class BrowserRun:
    """One recording opened in the headless browser."""

    state: ViewerState | None = None
    page_s: float | None = None
    """Until the viewer's page had started (its handle exists)."""
    open_s: float | None = None
    """Until the recording was open in it."""
    last_step_s: float | None = None
    """Until the recording's last step was loaded (scrubbable to the end); None: not within the timeout."""
    browser: str = ""
    """The Chromium driven."""
    renderer: str = ""
    screenshot_error: str = ""
    error: str = ""
    """Why the page stopped answering (the deadline's kill), if it did."""
    console_errors: list[str] = field(default_factory=list)


def open_in_browser(rrd: str | Path, timeout_s: float = 300.0, viewport: tuple[int, int] = (1280, 800),
                    screenshot: str | Path | None = None, last_step: int | None = None,
                    settle_s: float = 10.0) -> BrowserRun:
    """Serve ``rrd`` with ``snowlane review --web`` (loopback, free ports), open the printed URL in headless
    Chromium and poll the viewer until ``last_step`` (default: the file's) is loaded or ``timeout_s`` passes;
    ``screenshot``: then, ``settle_s`` later, save what the page shows.

    Chromium is started here (its own process group, a throw-away profile) and Playwright attaches to it over the
    DevTools protocol, so a viewer that never yields its main thread is killed at the deadline: a call into the
    page cannot time out by itself."""
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    from snowlane.logs.review import review

    chromium = find_chromium()
    if chromium is None:
        raise RuntimeError(browser_missing())
    rrd = Path(rrd)
    if last_step is None:
        last_step = rrd_summary(rrd)["last_step"]
    web_port, grpc_port, debug_port = _free_port(), _free_port(), _free_port()
    viewer = review(rrd, web=True, open_viewer=False, web_port=web_port, grpc_port=grpc_port)
    run = BrowserRun(browser=chromium)
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="snowlane-chromium-") as profile:
        try:
            # own process groups: ``rerun`` is a Python launcher whose child binary serves the page
            procs.append(subprocess.Popen(viewer.command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
            procs.append(subprocess.Popen([chromium, "--headless", "--no-sandbox", "--no-first-run",
                                           f"--remote-debugging-port={debug_port}", f"--user-data-dir={profile}",
                                           f"--window-size={viewport[0]},{viewport[1]}", *CHROMIUM_ARGS, "about:blank"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            _wait_for_port(web_port, procs[0], 30.0)
            _wait_for_port(debug_port, procs[1], 30.0)
            watchdog = threading.Timer(timeout_s, _stop_group, (procs[1],))
            watchdog.daemon = True
            with sync_playwright() as p:
                browser = p.chromium.connect_over_cdp(f"http://127.0.0.1:{debug_port}")
                watchdog.start()
                try:
                    page = browser.contexts[0].new_page() if browser.contexts else browser.new_page()
                    page.set_viewport_size({"width": viewport[0], "height": viewport[1]})
                    page.on("console", lambda m: run.console_errors.append(m.text) if m.type == "error" else None)
                    t0 = time.monotonic()
                    page.goto(viewer.url, timeout=timeout_s * 1000)
                    page.wait_for_function("window._handle !== undefined", timeout=timeout_s * 1000)
                    run.page_s = time.monotonic() - t0
                    run.renderer = page.evaluate(
                        "() => { const gl = document.createElement('canvas').getContext('webgl2');"
                        " const ext = gl && gl.getExtension('WEBGL_debug_renderer_info');"
                        " return ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : ''; }")
                    while time.monotonic() - t0 < timeout_s:
                        raw = page.evaluate("() => Array.from(window._handle.viewer_state())")
                        run.state = parse_viewer_state(bytes(raw))
                        now = time.monotonic() - t0
                        if run.state.recording_open and run.open_s is None:
                            run.open_s = now
                        if run.state.timelines.get("step", (0, -1))[1] >= last_step:
                            run.last_step_s = now
                            break
                        page.wait_for_timeout(250)
                    if screenshot is not None and run.last_step_s is not None:
                        page.wait_for_timeout(settle_s * 1000)  # images decode after their rows arrive
                        try:  # a viewer still busy may not give a frame: the timing stands without its picture
                            page.screenshot(path=str(screenshot), timeout=60_000)
                        except PlaywrightError as e:
                            run.screenshot_error = str(e).splitlines()[0]
                except PlaywrightError as e:  # the watchdog closed a page that never answered
                    run.error = str(e).splitlines()[0]
                finally:
                    watchdog.cancel()
                    try:
                        browser.close()
                    except PlaywrightError:
                        pass
        finally:
            for proc in procs:
                _stop_group(proc)
    return run


def _stop_group(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """Stop the launcher and every process it started (SIGTERM, then SIGKILL after ``grace_s``)."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                return  # the whole group is gone
        time.sleep(0.1)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


@dataclass(frozen=True)
class ViewerBenchConfig:
    """Arguments of ``snowlane bench viewer``."""

    recording: str = ""
    """The ``.rrd`` to open (e.g. runs/demo/session.rrd after ``make demo``)."""
    timeout_s: float = 300.0
    """Give up waiting for the last step after this long (s)."""
    width: int = 1280
    """Browser window width (px)."""
    height: int = 800
    """Browser window height (px)."""
    screenshot: str = ""
    """Also save what the page shows at the end (PNG); empty: none."""


def bench_viewer(cfg: ViewerBenchConfig) -> dict:
    """Seconds until the web viewer shows ``cfg.recording`` to its last step, with the file's chunk count."""
    path = Path(cfg.recording)
    if not path.is_file() or path.suffix != ".rrd":
        raise ValueError(f"recording must be an existing .rrd file, got {cfg.recording!r}")
    for name in ("timeout_s", "width", "height"):
        if getattr(cfg, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(cfg, name)}")
    summary = rrd_summary(path)
    run = open_in_browser(path, cfg.timeout_s, (cfg.width, cfg.height), cfg.screenshot or None, summary["last_step"])
    state = run.state
    return {"recording": str(path), **summary, "browser": Path(run.browser).name, "renderer": run.renderer,
            "viewport": [cfg.width, cfg.height], "page_s": _round(run.page_s), "recording_open_s": _round(run.open_s),
            "last_step_s": _round(run.last_step_s), "timed_out": run.last_step_s is None,
            "loaded_steps": list(state.timelines.get("step", (0, 0))) if state else None,
            "active_timeline": state.active_timeline if state else "",
            "views": [name for _, name, _ in state.views] if state else [],
            "console_errors": len(run.console_errors), "cpus": os.cpu_count(),
            "screenshot": cfg.screenshot or None, "screenshot_error": run.screenshot_error or None,
            "error": run.error or None}


def _round(v: float | None) -> float | None:
    return None if v is None else round(v, 2)
