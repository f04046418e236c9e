"""Recording drives for transfer and reading them back as data (snowlane record, transfer.dataset, Minari)."""

import json
import os
import shutil
import time

import numpy as np
import pytest
from conftest import synthetic_recording

from snowlane.cli import main
from snowlane.hil.car import CarNodeConfig, build_stack
from snowlane.hil.record import RecordConfig, record_inprocess
from snowlane.logs import messages as m
from snowlane.logs.reader import read_messages, read_truth
from snowlane.real.excite import ExciteConfig, Exciter
from snowlane.real.gamepad import JS_AXIS, JS_BUTTON, JS_EVENT, JS_INIT, GamepadConfig, GamepadPolicy, Joystick
from snowlane.transfer.dataset import load


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """12 s of an emulated driver on jetracer-tatami, excited, recorded in one process."""
    folder = tmp_path_factory.mktemp("rec") / "session-000"
    cfg = RecordConfig(manual=True, excite=True, desnow=False, minutes=0.2, progress=False)
    row = record_inprocess(cfg.twin(0), cfg.car(0), folder)
    return folder / "session.mcap", row


def test_a_recording_holds_what_the_car_had_and_no_truth(drive):
    path, row = drive
    raw = read_messages(path)
    meta = raw.metadata["snowlane"]
    assert "reality" not in json.dumps(raw.metadata) and meta["car_id"] == "jetracer"
    odom = [(msg, pub) for t, _, _, pub, msg in raw.messages if t == m.ODOM]
    stamps = np.array([m.stamp_seconds(msg) for msg, _ in odom])
    arrival = np.array([pub for _, pub in odom]) * 1e-9
    assert 0.9 * 200 * 12 < len(odom) <= 200 * 12 + 10  # every T265 sample (a few lost to gaps), not one a step
    late = arrival - stamps  # tatami's T265 output latency is 6 ms: no sample arrives sooner
    assert late.min() >= 0.006 - 1e-6 and late.min() < 0.006 + 0.005
    frames = [msg for t, _, _, _, msg in raw.messages if t == m.CAMERA]
    cmds = [msg for t, _, _, _, msg in raw.messages if t == m.CMD_SENT]
    # the frame's own stamp (period start + capture jitter) and the command's effective time (period start)
    fs = np.array([m.stamp_seconds(f) for f in frames])
    cs = np.array([m.stamp_seconds(c) for c in cmds])
    assert np.allclose(np.diff(cs), 1 / 30, atol=1e-6) and cs[0] == 0.0
    assert np.all(fs - np.round(fs * 30) / 30 >= 0) and np.any(fs - np.round(fs * 30) / 30 > 1e-4)
    assert row["excited_steps"] > 60 and row["departures"] == 0
    assert read_truth(path)  # the truth went to its own file
    assert (path.parent / "session.rrd").stat().st_size > 10_000  # and rerun's view beside it, by default


def test_the_dataset_aligns_transitions_windows_and_frames(drive):
    path, _ = drive
    ds = load(path.parent)
    assert len(ds.drives) >= 1 and not ds.report.to_dict()["skipped"]
    d = ds.drives[0]
    tr = ds.transitions()
    n = int(d.has_frame.sum()) - 1
    assert tr["observations"].shape[1] == 7 and len(tr["actions"]) >= n
    first = np.flatnonzero(d.has_frame)
    assert np.array_equal(tr["actions"][:3], d.action[first[:3]])
    assert np.array_equal(tr["next_observations"][0], d.inputs[first[1]])  # the next answered frame's inputs
    assert tr["truncations"].sum() + tr["terminations"].sum() == len(ds.drives)
    w = ds.windows(length=16, burn_in=8)
    assert w["observations"].shape[1:] == (24, 7) and w["mask"].all()  # one long drive: no padding
    assert np.array_equal(w["observations"][0], tr["observations"][:24])
    got = next(ds.frames())
    assert got[2].shape == (224, 224, 3) and got[2].dtype == np.uint8
    pose = d.t265_at(np.array([d.cmd_stamp[10]]))  # T265 interpolated at any stamp
    assert pose.shape == (1, 6) and np.isfinite(pose).all()


def test_faults_in_recordings_are_reported_and_skipped_never_fatal(tmp_path):
    good = synthetic_recording(tmp_path / "a" / "session.mcap")
    synthetic_recording(tmp_path / "b" / "session.mcap", corrupt=True)
    synthetic_recording(tmp_path / "c" / "session.mcap", jump_at=30)
    synthetic_recording(tmp_path / "d" / "session.mcap", car_id="another-car")
    torn = tmp_path / "e" / "session.mcap"
    torn.parent.mkdir()
    data = good.read_bytes()
    torn.write_bytes(data[: int(len(data) * 0.7)])  # a SIGKILLed writer
    ds = load(tmp_path)
    rows = {r["path"].split("/")[-2]: r for r in ds.report.files}
    assert rows["a"]["skipped"] == {} and rows["a"]["transitions"] == 59
    assert any("corrupt message on /cmd/sent" in k for k in rows["b"]["skipped"])
    assert rows["c"]["clock_jumps"] == 1 and rows["c"]["drives"] == 2  # split at the jump, both halves kept
    assert list(rows["d"]["skipped"]) == ["another car ('another-car', not 'jetracer')"] and rows["d"]["minutes"] == 0
    assert rows["e"]["torn"] and 0 < rows["e"]["transitions"] < 59
    assert {p.split("/")[-2] for p in ds.cars} == {"a", "b", "c", "e"}  # each read recording's car, by its path
    with pytest.raises(ValueError, match="ground-truth file"):
        load(good.with_name("session.truth.mcap"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no recordings"):
        load(tmp_path / "empty")


def test_data_info_and_minari_export_round_trip(drive, tmp_path, capsys):
    path, _ = drive
    assert main(["data", "info", str(path.parent)]) == 0
    out = capsys.readouterr().out
    assert "transitions" in out and "nothing skipped" in out
    root = tmp_path / "minari"
    assert main(["data", "export", str(path.parent), "--minari", "snowlane/test-v0", "--root", str(root)]) == 0
    import minari

    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        ds = minari.load_dataset("snowlane/test-v0")
        ours = load(path.parent)
        ep = next(iter(ds.iterate_episodes()))
        tr = ours.transitions()
        assert ds.total_steps == len(tr["actions"]) and ds.observation_space.shape == (7,)
        assert np.allclose(ep.actions[:5], tr["actions"][:5]) and np.allclose(ep.observations[1], tr["observations"][1])
        assert main(["data", "export", str(path.parent), "--minari", "snowlane/test-v0", "--root", str(root)]) == 2
    finally:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    shutil.rmtree(root)


def test_the_exciter_is_off_in_curves_junctions_and_off_centre():
    ex = Exciter(ExciteConfig(seed=1))
    straight = np.zeros(7, np.float32)
    curve = straight.copy(); curve[5] = 0.5  # curvature 1/m
    off = straight.copy(); off[0] = 0.1
    assert ex(0.1, 0.3, curve, False, 0.0) == (0.1, 0.3) and not ex.active
    assert ex(0.1, 0.3, off, False, 0.0) == (0.1, 0.3)
    assert ex(0.1, 0.3, straight, True, 0.0) == (0.1, 0.3)  # inside a junction (inputs from the map)
    outs = [ex(0.0, 0.3, straight, False, k / 30) for k in range(300)]
    steer = np.array([o[0] for o in outs])
    assert ex.active and set(np.round(np.abs(steer), 6)) == {0.15}  # +-amplitude steps
    assert len(np.flatnonzero(np.diff(steer))) >= 5  # several steps in 10 s
    again = Exciter(ExciteConfig(seed=1))
    again(0.1, 0.3, curve, False, 0.0)
    assert [again(0.0, 0.3, straight, False, k / 30) for k in range(300)] == outs  # seeded


def test_record_rejects_bad_arguments():
    with pytest.raises(ValueError, match="minutes"):
        RecordConfig(minutes=0).validate()
    with pytest.raises(ValueError, match="transport"):
        RecordConfig(transport="carrier-pigeon").validate()
    with pytest.raises(ValueError, match="--manual"):
        RecordConfig(manual=True, transport="zenoh").validate()
    with pytest.raises(ValueError, match="no gamepad at /nonexistent/js9"):
        build_stack(CarNodeConfig(policy="gamepad", gamepad_device="/nonexistent/js9"))


def test_the_gamepad_policy_reads_linux_joystick_events():
    r, w = os.pipe()
    pad = Joystick(f"/dev/fd/{r}")
    events = [JS_EVENT.pack(0, 0, JS_AXIS | JS_INIT, 0), JS_EVENT.pack(5, -16384, JS_AXIS, 0),
              JS_EVENT.pack(6, -32767, JS_AXIS, 3), JS_EVENT.pack(7, 1, JS_BUTTON, 4)]
    os.write(w, b"".join(events)[:-3])  # a partial event waits for the rest
    os.write(w, b"".join(events)[-3:])
    deadline = time.monotonic() + 5
    while pad.events < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    policy = GamepadPolicy.from_joystick(pad, GamepadConfig(max_throttle=0.5, deadman_button=4))
    steer, throttle = policy(np.zeros(7))
    assert steer == pytest.approx(-0.5, abs=1e-4) and throttle == pytest.approx(0.5)  # stick forward: drive
    pad.handle(JS_EVENT.pack(8, 0, JS_BUTTON, 4))  # dead-man released: stop
    assert list(policy(np.zeros(7))) == [0.0, 0.0]
    os.close(w)
    pad.close()


@pytest.mark.slow
def test_record_over_zenoh_writes_the_same_kind_of_recording(tmp_path):
    from snowlane.hil.record import record

    out = record(RecordConfig(reality="twin", policy="stanley", excite=True, desnow=False, minutes=0.2,
                              transport="zenoh", out=str(tmp_path), rrd=False, progress=False))
    ds = load(tmp_path)
    assert sorted(p.name for p in (tmp_path / "session-000").iterdir()) == ["session.mcap", "session.truth.mcap"]
    d = ds.drives[0]
    assert out["sessions"][0]["sim_s"] == pytest.approx(12.0, abs=0.1) and not ds.report.to_dict()["skipped"]
    assert len(d.t265) > 0.9 * 200 * 12  # every T265 sample, over the link too
    assert int(np.sum(np.abs(np.diff(d.action[:, 0])) > 0.1)) >= 5  # the car stack excited its steering


def test_first_minutes_cuts_each_recording_after_its_driving_time(tmp_path):
    from snowlane.transfer.dataset import first_minutes

    synthetic_recording(tmp_path / "a" / "session.mcap", steps=120)  # 4 s
    synthetic_recording(tmp_path / "b" / "session.mcap", steps=120)
    ds = load(tmp_path)
    cut = first_minutes(ds.drives, 1.5 / 60)
    assert len(cut) == 2 and all(abs(d.duration_s - 1.5) < 0.05 for d in cut)
    assert all(d.t265[-1, 0] < d.cmd_stamp[-1] + 1 / 30 and not d.terminal for d in cut)
