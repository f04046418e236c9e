"""Two-process HIL sessions over Zenoh on loopback (each starts a twin and a car process)."""

import dataclasses
import json

import numpy as np
import pytest

from snowlane.cli import main
from snowlane.hil.car import LOCKSTEP_WAIT_S, CarNodeConfig, build_stack
from snowlane.hil.faults import parse_fault
from snowlane.hil.session import SessionConfig, run_session
from snowlane.hil.twin import TwinConfig, TwinCore, run_inprocess
from snowlane.hil.twin_node import TwinNodeConfig
from snowlane.logs.reader import info, read_messages, read_session, read_truth
from snowlane.logs.rerun_log import rrd_entities

TWIN = TwinConfig(town="alder", seed=700_000_123, duration_s=2.0, camera_size=128)
NODE = TwinNodeConfig(progress=False)
CAR = CarNodeConfig(policy="stanley")


@pytest.mark.slow
def test_lockstep_session_equals_the_in_process_run(tmp_path):
    res = run_session(TWIN, dataclasses.replace(NODE, record=str(tmp_path)), CAR, SessionConfig(), quiet=True)
    assert res["exit_codes"] == {"twin": 0, "car": 0} and res["ended"] == "duration"
    assert res["drops"] == {} and res["latency_ms"]["n"] == 60
    truth = read_truth(tmp_path / "session.mcap")
    hil_xy = np.array([truth[k]["pose"][:2] for k in sorted(truth)])
    core = TwinCore(TWIN)
    stack = build_stack(CAR)  # the car node's own stack
    ref = run_inprocess(core, stack, 60)
    core.close()
    ref_xy = np.array([[t["x"], t["y"]] for t in ref])
    assert hil_xy.shape == ref_xy.shape
    assert np.array_equal(hil_xy, ref_xy)  # bit for bit
    assert np.ptp(ref_xy[:, 0]) + np.ptp(ref_xy[:, 1]) > 0.5  # the car did drive
    rows = rrd_entities(tmp_path / "session.rrd")  # rerun's own reader
    for entity in ("/camera/image", "/camera/centerline_true", "/camera/centerline_perceived",
                   "/series/lane/d_perceived", "/series/system/latency_ms", "/series/system/t265_confidence",
                   "/series/command/steering_applied", "/series/reward/lateral", "/map/car"):
        assert rows.get(entity, 0) >= 55, entity
    assert rows["/map/town"] >= 1


@pytest.mark.slow
def test_lockstep_equals_in_process_across_a_new_episode(tmp_path):
    """AR-CADPG for 25 s: the route ends and a new one starts at ~23.5 s. The old route's last T265 samples carry
    the old episode's number, so the car folds them in before it resets, as the in-process run does."""
    from snowlane.hil.car import build_stack

    twin = TwinConfig(town="alder", seed=700_000_000, duration_s=25.0)
    car = CarNodeConfig(policy="ar-cadpg")
    res = run_session(twin, dataclasses.replace(NODE, record=str(tmp_path)), car, SessionConfig(), quiet=True)
    assert res["episodes"] >= 2
    truth = read_truth(tmp_path / "session.mcap")
    hil_xy = np.array([truth[k]["pose"][:2] for k in sorted(truth)])
    core = TwinCore(twin)
    ref = run_inprocess(core, build_stack(car), len(hil_xy))
    core.close()
    assert np.array_equal(hil_xy, np.array([[t["x"], t["y"]] for t in ref]))


@pytest.mark.slow
def test_a_lockstep_session_repeats_exactly_under_load():
    """The same seed twice, the second time with two CPU hogs beside it (this machine's two cores busy): a
    lock-step twin waits for a slow car instead of stepping without it, so the summaries are identical."""
    import subprocess

    twin = dataclasses.replace(TWIN, duration_s=3.0)
    node = dataclasses.replace(NODE, lockstep_timeout_s=0.05)  # shorter than a loaded car's frame: waited out
    keys = ("sim_s", "distance_m", "rmse_m", "departures", "episodes", "failsafe_trips")
    quiet = run_session(twin, node, CAR, SessionConfig(), quiet=True)
    hogs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(2)]
    try:
        loaded = run_session(twin, node, CAR, SessionConfig(), quiet=True)
    finally:
        for h in hogs:
            h.kill()
    assert quiet["exit_codes"] == loaded["exit_codes"] == {"twin": 0, "car": 0}
    assert {k: quiet[k] for k in keys} == {k: loaded[k] for k in keys}
    assert quiet["twin"]["lockstep_timeouts"] == loaded["twin"]["lockstep_timeouts"] == 0


@pytest.mark.slow
def test_a_lockstep_session_waits_out_a_slow_twin_and_makes_good_lost_messages():
    """Frames that reach the car later than its frame watchdog's timeout (a twin slowed down by a busy machine; here
    every frame is held 0.25 s against a 0.15 s timeout), a fifth of them never sent and a fifth of the commands
    corrupted on the way change nothing in lock-step: the sim waits too, so the car does not stop the wheels, and
    each side sends its last message again while it waits for the other. T265 samples that come after their frame
    and a map 0.8 s late (longer than a real-time car waits, and from the first frame, before the twin's first
    status says its clock) are waited for. The drive is the one without them."""
    twin = dataclasses.replace(TWIN, duration_s=1.0)
    car = dataclasses.replace(CAR, frame_timeout_s=0.15)
    keys = ("sim_s", "distance_m", "rmse_m", "departures", "episodes", "failsafe_trips")
    prompt = run_session(twin, NODE, car, SessionConfig(), quiet=True)
    late = run_session(twin, NODE, car, SessionConfig(), [parse_fault("camera/image:delay=0.25,drop=0.2"),
                                                          parse_fault("cmd:corrupt=0.2"),
                                                          parse_fault("t265/odom:delay=0.4"),  # after their frames
                                                          parse_fault("map:delay=0.8")], quiet=True)
    assert prompt["exit_codes"] == late["exit_codes"] == {"twin": 0, "car": 0}
    assert {k: prompt[k] for k in keys} == {k: late[k] for k in keys}
    assert late["car"]["watchdog"] == [] and late["twin"]["lockstep_timeouts"] == 0
    assert late["car"]["routes_without_map"] == 0 and late["car"]["odometry_waits_timed_out"] == 0
    assert late["twin"]["lockstep_resends"] > 0 and late["car"]["command_repeats"] > 0
    # a repeat the twin already has is a duplicate, not a drop (one whose original was corrupted is accepted)
    assert "cmd:stale" not in late["twin"]["drop_reasons"], late["twin"]["drop_reasons"]
    assert prompt["twin"]["lockstep_resends"] == prompt["car"]["command_repeats"] == 0
    assert late["twin"]["wall_s"] >= 30 * 0.25  # the frames were late


def test_a_car_relaxes_its_frame_watchdog_only_when_told_lock_step_and_the_twin_does_not_say_real_time():
    from snowlane.hil.car import CarNode

    node = CarNode.__new__(CarNode)  # the decision alone, no link
    for told, twin_says, relaxed in ((True, "lockstep", True), (True, "realtime", False), (True, None, True),
                                     (False, "lockstep", False), (False, None, False)):
        node.cfg, node.twin_state = dataclasses.replace(CAR, lockstep=told), {"clock": twin_says} if twin_says else {}
        assert node._lockstep() is relaxed, (told, twin_says)
    for told, twin_says, wait in ((True, "lockstep", LOCKSTEP_WAIT_S), (True, None, LOCKSTEP_WAIT_S),
                                  (True, "realtime", 0.25), (False, None, 0.25), (False, "lockstep", 0.25)):
        node.cfg, node.twin_state = dataclasses.replace(CAR, lockstep=told), {"clock": twin_says} if twin_says else {}
        assert node._wait_s(0.25) == wait, (told, twin_says)  # data waits: lock-step from the first frame on


@pytest.mark.slow
def test_commands_stop_then_the_twin_failsafe_brakes_within_0_2_s():
    twin = dataclasses.replace(TWIN, duration_s=3.0)
    res = run_session(twin, dataclasses.replace(NODE, clock="realtime"), CAR, SessionConfig(),
                      [parse_fault("cmd:stop=1.5")], quiet=True)
    t = res["twin"]
    assert res["exit_codes"]["twin"] == 0 and t["failsafe_trips"] >= 1
    assert t["wall_s"] >= 0.95 * t["sim_s"]  # real time: the twin keeps the wall clock, however fast the car answers
    # ... less what it slipped when it fell behind (never caught up in a burst); the machine's load is reported
    assert t["sim_s"] + t["realtime_slipped_s"] - 0.05 <= t["wall_s"] <= t["sim_s"] + t["realtime_slipped_s"] + 1.0
    assert set(res["machine"]) == {"busy_pct", "steal_pct"} and 0 <= res["machine"]["steal_pct"] <= 100
    first = t["failsafe"][0]
    # commands flowed until the stop (1.5 s of frame stamps): the last answer arrived within this session's own
    # slowest camera->command latency and one period of it (a loaded car answers a frame a few periods late),
    # and the brake's delay is on the sim clock
    late = t["latency_ms"]["max"] / 1000 + 1 / 30
    assert first["brake_after_s"] <= 0.2 and 0.0 < first["last_command_t"] <= 1.5 + late + 1e-9


@pytest.mark.slow
def test_frames_stop_then_the_car_stops_and_reports_it():
    twin = dataclasses.replace(TWIN, duration_s=3.0)
    res = run_session(twin, dataclasses.replace(NODE, clock="realtime"),
                      dataclasses.replace(CAR, frame_timeout_s=0.2), SessionConfig(),
                      [parse_fault("camera/image:stop=1.5")], quiet=True)
    car = res["car"]
    assert res["exit_codes"] == {"twin": 0, "car": 0}
    assert any(w["reason"] == "frames" for w in car["watchdog"]) and res["watchdog_trips"] >= 1


@pytest.mark.slow
def test_t265_stops_then_the_car_watchdog_stops_the_car_without_waiting_on_every_frame():
    twin = dataclasses.replace(TWIN, duration_s=3.0)
    res = run_session(twin, dataclasses.replace(NODE, clock="realtime"), CAR, SessionConfig(),
                      [parse_fault("t265/odom:stop=1.5")], quiet=True)
    car = res["car"]
    assert res["exit_codes"] == {"twin": 0, "car": 0}
    assert [w["reason"] for w in car["watchdog"]] == ["odometry"]
    # one wait for the lost sample, then the watchdog acts. A sample that reaches a loaded car after a wait gave up
    # on it re-arms the wait once more (2 in a CI run with a perception fine-tuning beside it), but never a wait on
    # each of the ~45 frames after the stop
    assert 1 <= car["odometry_waits_timed_out"] <= 3


@pytest.mark.slow
def test_corrupted_and_duplicated_messages_are_counted_and_crash_nothing(tmp_path):
    res = run_session(TWIN, dataclasses.replace(NODE, record=str(tmp_path)), CAR, SessionConfig(),
                      [parse_fault("camera/image:corrupt=0.2"), parse_fault("cmd:corrupt=0.2,duplicate=0.2"),
                       parse_fault("t265/odom:corrupt=0.1")], quiet=True)
    assert res["exit_codes"] == {"twin": 0, "car": 0} and res["ended"] == "duration"
    assert res["drops"].get("camera/image", 0) > 0 and res["drops"].get("cmd", 0) > 0
    assert res["drops"].get("t265/odom", 0) > 0
    rec = info(tmp_path / "session.mcap")  # drops are events in the recording; car-computable rewards too
    assert rec["events"].get("drop", 0) > 0 and rec["topics"]["/reward"] == rec["steps"] == 60


@pytest.mark.slow
def test_killed_car_ends_the_session_with_the_car_braked(capsys):
    argv = ["hil", "session", "--policy", "stanley", "--town", "alder", "--duration-s", "30", "--camera-size", "128",
            "--clock", "realtime", "--kill", "car@8", "--car-lost-s", "1.0", "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["killed"]["process"] == "car" and res["ended"] == "car lost"
    assert res["failsafe_trips"] >= 1 and res["twin"]["failsafe"][0]["brake_after_s"] <= 0.2


@pytest.mark.slow
def test_killed_twin_trips_the_car_watchdog_and_the_car_ends_cleanly(capsys):
    argv = ["hil", "session", "--policy", "stanley", "--town", "alder", "--duration-s", "30", "--camera-size", "128",
            "--clock", "realtime", "--kill", "twin@6", "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["killed"]["process"] == "twin" and res["exit_codes"]["car"] == 0
    trips = [w["reason"] for w in res["car"]["watchdog"]]
    # the frames stop: the frame watchdog ends the car. On a machine with three jobs on two cores (a CI run beside a
    # CPU hog and a HIL session) the T265's samples once fell 0.5 s behind a frame first: an odometry trip before it
    assert res["car"]["ended"] == "twin lost" and trips[-1:] == ["frames"] and set(trips) <= {"odometry", "frames"}, trips


def test_bad_session_arguments_are_named(capsys):
    assert main(["hil", "session", "--kill", "car@soon"]) == 2
    assert "--kill" in capsys.readouterr().err
    assert main(["hil", "session", "--fault", "cmd:explode=1"]) == 2
    assert "unknown" in capsys.readouterr().err


def test_a_missing_peer_is_a_clear_error(capsys):
    assert main(["hil", "car", "--policy", "none", "--start-timeout-s", "0.5", "--connect", "tcp/127.0.0.1:1"]) == 1
    assert "no twin came alive" in capsys.readouterr().err


@pytest.mark.slow
def test_a_session_under_a_profile_records_what_the_car_saw_and_keeps_the_profile_to_the_truth(tmp_path):
    twin = dataclasses.replace(TWIN, reality="jetracer-tatami", duration_s=3.0)
    res = run_session(twin, dataclasses.replace(NODE, record=str(tmp_path)), CAR, SessionConfig(), quiet=True)
    assert res["exit_codes"] == {"twin": 0, "car": 0} and res["ended"] == "duration"
    # the tatami camera drops ~2 % of frames: those are not sent, so fewer commands than steps, none waited for
    assert res["twin"]["frames"] <= res["twin"]["steps"] and res["twin"]["lockstep_timeouts"] == 0
    main_bytes = (tmp_path / "session.mcap").read_bytes()
    for secret in (b"jetracer-tatami", b"dead_time_s", b"steer_asymmetry", b"capture_aspect", b"drift_fraction", b"/cmd/applied"):
        assert secret not in main_bytes, secret
    truth_bytes = (tmp_path / "session.truth.mcap").read_bytes()
    assert b"jetracer-tatami" in truth_bytes and b"steer_asymmetry" in truth_bytes and b"/cmd/applied" in truth_bytes
    s = read_session(tmp_path / "session.mcap")
    assert sum(len(e) for e in s.episodes) >= 80
    # how the car ran, for whoever fine-tunes on the file: its policy, inputs and whether it desnowed
    car_meta = read_messages(tmp_path / "session.mcap", set()).metadata["car"]
    assert {k: car_meta[k] for k in ("policy", "inputs", "desnow")} == {
        "policy": CAR.policy, "inputs": CAR.inputs, "desnow": str(CAR.desnow)}
    # frame arrival to command, as the car's file tells it: its compute time, a few ms here
    lat = np.concatenate([e.latency_ms for e in s.episodes])
    assert 0.0 < np.nanmedian(lat) < 100.0, np.nanmedian(lat)
    # the same session in one process, through the same codecs, drives the same path
    core = TwinCore(twin)
    stack = build_stack(CAR)  # the car node's own stack
    ref = run_inprocess(core, stack, 90)
    core.close()
    truth = read_truth(tmp_path / "session.mcap")
    assert np.array_equal(np.array([truth[k]["pose"][:2] for k in sorted(truth)]),
                          np.array([[t["x"], t["y"]] for t in ref]))
