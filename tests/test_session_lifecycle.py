"""A HIL session's processes: bad configs named before any start, a child that fails to start ends the
session with its own line, and no child outlives a session however it ends."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from snowlane.cli import main


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("argv,what", [
    (["--town", "atlantis"], "unknown town"),
    (["--duration-s", "nan"], "duration_s"),
    (["--duration-s", "inf"], "duration_s"),
    (["--lockstep-timeout-s", "nan"], "lockstep_timeout_s"),
    (["--frame-timeout-s", "-1"], "frame_timeout_s"),
    (["--policy", "no-such-policy"], "no-such-policy"),
])
def test_bad_session_configs_are_named_before_any_process_starts(argv, what, capsys):
    t0 = time.monotonic()
    assert main(["hil", "session", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and what in err
    assert time.monotonic() - t0 < 20  # was 24-127 s: the twin's start timeout


def test_a_calibration_that_says_true_is_refused(tmp_path, capsys):
    cal = tmp_path / "cal.json"
    cal.write_text('{"steering_gain": true}')
    assert main(["hil", "car", "--policy", "stanley", "--calibration", str(cal)]) == 2
    assert "steering_gain must be a finite number" in capsys.readouterr().err


@pytest.mark.slow
def test_a_child_that_fails_to_start_ends_the_session_with_its_own_error(capsys):
    with socket.socket() as s:  # the link's port is taken: the twin cannot listen
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = main(["hil", "session", "--policy", "stanley", "--port", str(port), "--duration-s", "5",
                   "--camera-size", "64", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1
    assert "hil twin failed to start" in err[0] and "could not open the Zenoh session" in err[0]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_no_child_outlives_a_session(sig, tmp_path):
    session = subprocess.Popen([sys.executable, "-m", "snowlane.cli", "hil", "session", "--policy", "stanley",
                                "--duration-s", "120", "--camera-size", "64", "--clock", "realtime", "--no-progress"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               # a suite started in the background inherits SIGINT ignored (POSIX); a terminal's is not
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        kids: list[int] = []
        while len(kids) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
            kids = _children(session.pid)
        assert len(kids) == 2, "the twin and the car never started"
        time.sleep(3.0)  # let them connect and run
        os.kill(session.pid, sig)
        session.wait(30)
        gone = time.monotonic() + 20
        while any(_alive(k) for k in kids) and time.monotonic() < gone:
            time.sleep(0.1)
        assert not any(_alive(k) for k in kids), f"children left after {sig.name}: {[k for k in kids if _alive(k)]}"
    finally:
        if session.poll() is None:
            session.kill()
        for k in _children(session.pid):
            os.kill(k, signal.SIGKILL)
