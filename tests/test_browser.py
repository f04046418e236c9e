"""The web viewer in a real (headless) browser: ``snowlane review --web`` serves a recording, Chromium opens the
URL it prints, and the viewer itself reports the recording open, its last step loaded and the project's layout.
Skipped, with the reason, where Playwright or a Chromium is not installed."""

import re

import pytest

from snowlane.agents.classical import Stanley
from snowlane.eval.rollout import run_episode
from snowlane.logs.browser import browser_missing, open_in_browser, parse_viewer_state, rrd_summary
from snowlane.logs.recording import RolloutRecorder, session_metadata
from snowlane.sim.env import LaneKeepingEnv

LAYOUT = {  # view name -> origin: every panel of rerun_log.blueprint()
    "camera": "/camera", "desnowed": "/camera/desnowed", "attention": "/camera/attention", "top-down": "/map",
    "events": "/events", "d (m)": "/series/lane", "phi (rad)": "/series/lane", "v (m/s)": "/series/lane",
    "steering, throttle (-1..1)": "/series/command", "reward: lane": "/series/reward", "reward: driving": "/series/reward",
    "camera to command (ms)": "/series/system", "T265 confidence (0-3)": "/series/system"}


@pytest.mark.slow
def test_the_web_viewer_opens_the_recording_with_the_default_layout(tmp_path):
    reason = browser_missing()
    if reason:
        pytest.skip(reason)
    rec = RolloutRecorder(tmp_path, "ep", session_metadata({"town": "maple"}, "stanley", 5), mcap=False)
    run_episode(LaneKeepingEnv(width=96, height=96), Stanley(), seed=5, max_steps=90, recorder=rec)
    rec.close()
    rrd = tmp_path / "ep.rrd"
    last = rrd_summary(rrd)["last_step"]
    assert last >= 89

    run = open_in_browser(rrd, timeout_s=240.0, viewport=(1024, 700), screenshot=tmp_path / "page.png", settle_s=2.0)
    assert run.last_step_s is not None, f"the last step was not loaded in 240 s: {run.state}"
    state = run.state
    assert state.recording_open and "app_id=snowlane" in state.location
    assert state.timelines["step"] == (0, last)
    assert state.active_timeline == "sim_time"  # the twin's clock, not the writer's wall clock
    shown = {name: origin for _, name, origin in state.views}
    assert shown == LAYOUT
    kinds = {name: kind for kind, name, _ in state.views}
    assert kinds["events"] == "TextLog" and kinds["d (m)"] == "TimeSeries" and kinds["top-down"] == "2D"
    assert (tmp_path / "page.png").stat().st_size > 10_000
    # no error of ours in the console: offline, the viewer's own font and examples-list fetches fail, nothing else
    ours = [e for e in run.console_errors if not re.search(r"net::ERR_|Failed to fetch", e)]
    assert not ours, ours
    assert run.open_s <= run.last_step_s


def test_the_viewer_state_decoder_reads_what_the_page_reports():
    """Bytes the web handle gave for the demo recording (rerun 0.46.1), cut to one timeline and two views; a
    message cut short is an error that says so, not a wrong state."""

    def field(number: int, payload: bytes) -> bytes:
        return bytes([number << 3 | 2, len(payload)]) + payload

    def varint(number: int, value: int) -> bytes:
        out = bytearray([number << 3])
        while True:
            out.append(value & 0x7F | (0x80 if value > 0x7F else 0))
            value >>= 7
            if not value:
                return bytes(out)

    timeline = field(1, field(1, b"step")) + varint(2, 1) + field(3, varint(2, 1800))
    active = field(1, field(1, b"sim_time"))
    msg = (field(1, b"about:recording?app_id=snowlane&recording_id=c287") + field(3, field(2, timeline) + field(3, active))
           + field(5, field(1, b"id-1") + field(2, b"TimeSeries") + field(3, b"d (m)") + field(4, b"/series/lane"))
           + field(5, field(1, b"id-2") + field(2, b"2D") + field(3, b"top-down") + field(4, b"/map")))
    state = parse_viewer_state(msg)
    assert state.recording_open and state.timelines == {"step": (0, 1800)} and state.active_timeline == "sim_time"
    assert state.views == [("TimeSeries", "d (m)", "/series/lane"), ("2D", "top-down", "/map")]
    assert not parse_viewer_state(field(1, b"rerun://_examples.rerun.io:443/catalog")).recording_open
    with pytest.raises(ValueError, match="past the end"):
        parse_viewer_state(msg[:-3])
