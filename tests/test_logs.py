import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from snowlane.agents.classical import Stanley
from snowlane.cli import main
from snowlane.eval.rollout import run_episode
from snowlane.logs.reader import read_session, read_truth
from snowlane.logs.recording import RolloutRecorder, session_metadata
from snowlane.logs.rerun_log import rrd_entities
from snowlane.logs.review import review
from snowlane.sim.env import LaneKeepingEnv


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rec")
    env = LaneKeepingEnv(width=224, height=224)
    rec = RolloutRecorder(folder, "ep", session_metadata({"town": "maple"}, "stanley", 3))
    log = run_episode(env, Stanley(), seed=3, max_steps=150, recorder=rec)
    rec.close()
    return folder, log


def test_session_round_trip_gives_episodes_as_arrays(recorded):
    folder, log = recorded
    s = read_session(folder / "ep.mcap")
    assert not s.truncated and len(s.episodes) == 1
    e = s.episodes[0]
    assert len(e) == log.steps == 150
    assert e.frames.shape == (150, 224, 224, 3) and e.frames.dtype == np.uint8
    assert np.allclose(e.odom[:, 0], log.x, atol=1e-9) and np.allclose(e.odom[:, 1], log.y, atol=1e-9)
    applied = read_truth(folder / "ep.mcap")  # what the actuators executed is the twin's truth, not the car's
    assert np.allclose([applied[int(k)]["applied"][0] for k in e.step], log.steering, atol=1e-6)
    assert np.allclose(e.inputs[:, 0], log.lateral_error_m, atol=1e-6)
    assert np.allclose(e.reward, log.reward, atol=1e-4)
    assert np.allclose(np.diff(e.time_s), 1 / 30, atol=1e-6)
    assert json.loads(s.metadata["config"]) == {"town": "maple"} and s.metadata["schema_version"] == "2"


def test_ground_truth_lives_in_its_own_file(recorded):
    folder, _ = recorded
    s = read_session(folder / "ep.mcap")
    assert not any(k.startswith("/truth") for k in s.counts)
    truth = read_truth(folder / "ep.mcap")
    assert len(truth) == 150 and set(truth[1]["lane"]) == {"d", "phi", "c0", "c1", "c2", "c3"}


def test_five_minutes_at_30_hz_stay_under_100_mb(recorded):
    folder, log = recorded
    per_step = (folder / "ep.mcap").stat().st_size / log.steps
    assert per_step * 30 * 300 < 100e6


def test_logs_info_cli(recorded, capsys):
    folder, _ = recorded
    assert main(["logs", "info", str(folder / "ep.mcap"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 1 and out["steps"] == 150 and out["drops"] == 0 and not out["truncated"]
    assert out["topics"]["/camera/image/compressed"] == 150
    assert out["duration_s"] == pytest.approx(149 / 30, abs=1e-3)
    assert out["per_episode"] == [{"episode": 0, "steps": 150, "sim_time_s": pytest.approx(149 / 30, abs=1e-3),
                                   "ended": out["per_episode"][0]["ended"]}]
    assert out["per_episode"][0]["ended"] not in ("", None, "not recorded", "torn")
    assert main(["logs", "info", str(folder / "ep.mcap")]) == 0
    assert f"episode 0: 150 steps, 5.0 s, ended: {out['per_episode'][0]['ended']}" in capsys.readouterr().out
    assert main(["logs", "info", str(folder / "ep.truth.mcap"), "--json"]) == 0  # the truth file says what it is
    truth = json.loads(capsys.readouterr().out)
    assert truth["kind"] == "truth" and truth["steps"] == 150 and truth["dataset_file"] == str(folder / "ep.mcap")
    assert main(["logs", "info", str(folder / "ep.truth.mcap")]) == 0
    text = capsys.readouterr().out
    assert "the ground truth of" in text and "episode(s)" not in text


def test_logs_info_says_why_each_episode_ended(tmp_path):
    from conftest import synthetic_recording

    from snowlane.logs.reader import format_info, info

    path = synthetic_recording(tmp_path / "s.mcap")
    res = info(path)
    assert [e["ended"] for e in res["per_episode"]] == ["duration"]
    assert "episode 0: 60 steps" in format_info(res) and "ended: duration" in format_info(res)


def test_commands_that_take_a_recording_take_its_folder_too(recorded, capsys):
    folder, _ = recorded
    assert main(["logs", "info", str(folder), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 150
    rrd = review(folder, open_viewer=False).rrd  # the folder's rerun file
    assert rrd == folder / "ep.rrd"
    assert main(["data", "info", str(folder), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["recordings"] == 1


def test_rrd_has_every_entity_and_a_row_per_step(recorded):
    folder, _ = recorded
    rows = rrd_entities(folder / "ep.rrd")
    for entity in ("/camera/image", "/camera/centerline_true", "/map/car", "/series/lane/d",
                   "/series/command/steering_cmd", "/series/command/steering_applied", "/series/reward/progress"):
        assert rows.get(entity) == 150, entity
    assert rows["/map/town"] == 1 and rows["/map/route"] == 1


def test_review_converts_a_dataset(recorded):
    from snowlane.logs.rerun_log import rrd_steps

    folder, _ = recorded
    v = review(folder / "ep.mcap", open_viewer=False)
    rows = rrd_entities(v.rrd)
    assert v.rrd.exists() and rows["/camera/image"] == 150 and v.url is None
    assert rows["/map/odometry_car"] == 150 and rows["/map/odometry"] == 1  # the car each step, its path once
    assert rrd_steps(v.rrd, "/map/odometry") == [1]  # from the episode's first step
    assert rows["/series/lane/d_perceived"] == 150 and rows["/series/command/steering_cmd"] == 150
    # what the car's file holds beyond that: its perceived centreline over the frame, latency, T265 confidence
    assert rows["/camera/centerline_perceived"] >= 140
    assert rows["/series/system/latency_ms"] == 150 and rows["/series/system/t265_confidence"] == 150
    s = read_session(folder / "ep.mcap")
    assert np.isfinite(s.episodes[0].latency_ms).all() and set(s.episodes[0].confidence) == {3}
    assert rrd_steps(v.rrd, "/events") == [1, 150]  # the episode's start and end, at its first and last steps


def test_the_web_viewer_listens_on_this_machine_only_unless_asked(recorded, capsys):
    from snowlane.cli import main

    folder, _ = recorded
    v = review(folder / "ep.rrd", web=True, open_viewer=False)
    assert v.command[v.command.index("--bind") + 1] == "127.0.0.1" and not v.shared
    assert v.url == "http://127.0.0.1:9090?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    shared = review(folder / "ep.rrd", web=True, open_viewer=False, bind="10.0.0.5", web_port=8080, grpc_port=8081)
    assert shared.shared and shared.url.startswith("http://10.0.0.5:8080?url=") and "10.0.0.5%3A8081" in shared.url
    with pytest.raises(ValueError, match="bind"):
        review(folder / "ep.rrd", web=True, open_viewer=False, bind="not an address")
    assert main(["review", str(folder / "ep.rrd"), "--web", "--no-open"]) == 0
    out = capsys.readouterr().out
    assert "--bind 127.0.0.1" in out and "open http://127.0.0.1:9090?url=" in out  # --no-open prints the URL too
    assert main(["review", str(folder / "ep.rrd"), "--web", "--no-open", "--web-port", "0"]) == 2


def test_bad_and_missing_files_give_clear_errors(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello, not mcap")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_session(bad)
    assert main(["logs", "info", str(tmp_path / "none.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_a_torn_file_still_reads_up_to_its_last_chunk(recorded, tmp_path):
    folder, _ = recorded
    data = (folder / "ep.mcap").read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) * 2 // 3])
    s = read_session(torn, frames=False)
    assert s.truncated and 0 < sum(len(e) for e in s.episodes) < 150


CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from snowlane.logs.recorder import SessionRecorder, StepRecord
    from snowlane.logs.rerun_log import RerunRecorder
    out = sys.argv[1]
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    with SessionRecorder(out + "/kill.mcap", {"test": "kill"}) as rec, RerunRecorder(out + "/kill.rrd") as rr:
        rec.start_episode(0.0)
        for k in range(100000):
            t = k / 30
            rec.step(StepRecord(t, k, (t, 0, 0, 1, 0, 0), (0.1, 0.2), (0.1, 0.2), np.zeros(7), {"progress": 1.0},
                                frame, None))
            rr.log_step(k, t, image=frame, pose=None, lane={"d": 0.01 * k}, command=(0.1, 0.2), applied=(0.1, 0.2))
            print(k, time.monotonic(), flush=True)
            time.sleep(1 / 30)
""")


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_sigkill_of_the_recorder_loses_at_most_the_last_second(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    written = []
    start = time.monotonic()
    while time.monotonic() - start < 60:
        line = proc.stdout.readline()
        if not line:
            break
        k, t = line.split()
        written.append((int(k), float(t)))
        if int(k) >= 100:  # ~3.3 s of recording
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    last_k, last_t = written[-1]
    one_second_before = max(k for k, t in written if t <= last_t - 1.0)
    s = read_session(tmp_path / "kill.mcap", frames=True)
    got = sum(len(e) for e in s.episodes)
    assert got >= one_second_before + 1
    assert s.metadata["test"] == "kill"
    rows = rrd_entities(tmp_path / "kill.rrd")
    for entity in ("/camera/image", "/series/lane/d", "/series/command/steering_cmd"):
        assert rows.get(entity, 0) >= one_second_before + 1, (entity, rows.get(entity))


def test_each_episode_keeps_its_own_map_on_the_timeline(tmp_path):
    """Static map data would keep only the last episode's town and route: each is logged from its episode's first
    step, so scrubbing to any step shows that step's map."""
    from snowlane.logs.recording import Recording
    from snowlane.logs.rerun_log import rrd_steps

    env = LaneKeepingEnv(width=64, height=64)
    with Recording(tmp_path, "s", {"source": "test"}, mcap=False) as rec:
        for first, seed in ((0, 1), (40, 2), (95, 3)):
            env.reset(seed=seed)
            rec.begin_episode(first / 30, env, step=first)
            rec.event("failsafe", first / 30 + 1.0, last_command_t=0.5)
            rec.end_episode(first / 30 + 1.2, "departure")
    assert rrd_steps(tmp_path / "s.rrd", "/map/route") == [0, 40, 95]
    assert rrd_steps(tmp_path / "s.rrd", "/map/town") == [0, 40, 95]
    assert rrd_steps(tmp_path / "s.rrd", "/map/path") == [0, 40, 95]  # each episode's driven path starts empty
    assert len(rrd_steps(tmp_path / "s.rrd", "/events")) == 9  # start, failsafe, end per episode, on the timeline
    assert None not in rrd_steps(tmp_path / "s.rrd", "/events")
    from rerun.chunk import RrdReader

    texts = [t for ch in RrdReader(tmp_path / "s.rrd").stream() if ch.entity_path == "/events"
             for t in ch.to_record_batch().column("TextLog:text").to_pylist()]
    assert [t[0] for t in texts].count("episode_end: departure") == 3
    assert sum(t[0].startswith("failsafe (last_command_t=") for t in texts) == 3
    # the same events as markers in the plots: starts grey, failsafe trips and departures red (one static style row)
    assert rrd_steps(tmp_path / "s.rrd", "/series/events/episode") == [None, 0, 40, 95]
    assert rrd_steps(tmp_path / "s.rrd", "/series/events/warning") == [None] + [0, 0, 40, 40, 95, 95]


def test_overlays_stay_on_the_camera_frame_and_the_attention_is_colour_mapped_over_it(tmp_path):
    from rerun.chunk import RrdReader

    from snowlane.logs.rerun_log import RerunRecorder

    with RerunRecorder(tmp_path / "r.rrd") as rec:
        line = np.c_[np.full(20, 30.0), np.linspace(0.0, 120.0, 20)]  # runs 56 px past the bottom of a 64 px frame
        att = np.zeros((6, 6))
        att[2, 3] = 1.0
        rec.log_step(0, 0.0, image=np.zeros((64, 64, 3), np.uint8), centerline_true_px=line, attention=att)
    strips = [ch.to_record_batch().column("LineStrips2D:strips").to_pylist() for ch in RrdReader(tmp_path / "r.rrd").stream()
              if ch.entity_path == "/camera/centerline_true"]
    ys = np.array(strips[0][0][0])[:, 1]
    assert len(ys) == 10 and ys.max() <= 63  # the points on the frame only
    rows = rrd_entities(tmp_path / "r.rrd")
    assert rows["/camera/attention"] == 1 and rows["/camera/attention_overlay"] == 1


def test_a_clean_close_compacts_the_recording_into_few_chunks(tmp_path):
    from rerun.chunk import RrdReader

    from snowlane.logs.rerun_log import RerunRecorder

    def write(path, compact):
        with RerunRecorder(path, compact=compact, flush_every_s=0.0) as rec:  # a flush a step: many small chunks
            for k in range(200):
                rec.log_step(k, k / 30, lane={"d": 0.01 * k, "phi": 0.0}, command=(0.1, 0.3), latency_ms=2.0)
        return sum(1 for _ in RrdReader(path).stream()), rrd_entities(path)

    raw_chunks, raw_rows = write(tmp_path / "raw.rrd", compact=False)
    chunks, rows = write(tmp_path / "compact.rrd", compact=True)
    assert chunks * 5 < raw_chunks and rows == raw_rows  # the same rows in far fewer chunks
    assert not list(tmp_path.glob("*.compacting"))
    from snowlane.logs.rerun_log import compact_rrd

    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording")
    assert not compact_rrd(junk) and junk.read_bytes() == b"not a recording"  # a failed compaction loses nothing
