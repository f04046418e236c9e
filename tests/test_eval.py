import json

import numpy as np
import pytest

from snowlane.cli import main
from snowlane.contract.metrics import lateral_metrics
from snowlane.eval.protocol import EvalConfig, bootstrap_ci, evaluate_policy
from snowlane.seeds import EVALUATION_SEED_BASE, VALIDATION_SEED_BASE, train_seed
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.wrappers import ActionDeadTime, ImageAblation, RandomActionPerturbation


def test_metrics_match_the_paper_definitions():
    e = np.array([0.1, -0.1, 0.3, -0.1])
    m = lateral_metrics(e, 0.4)
    assert m["rmse_m"] == pytest.approx(np.sqrt(np.mean(e ** 2)))
    assert m["nrmse"] == pytest.approx(m["rmse_m"] / 0.4)
    assert m["std_m"] == pytest.approx(np.std(e))
    with pytest.raises(ValueError, match="empty"):
        lateral_metrics(np.array([]), 0.4)


def test_seed_ranges_are_disjoint():
    assert train_seed(99, 999_999) < VALIDATION_SEED_BASE < VALIDATION_SEED_BASE + 10_000 < EVALUATION_SEED_BASE
    with pytest.raises(ValueError):
        train_seed(100, 0)


def test_protocol_is_deterministic_and_parallel_runs_agree():
    cfg = EvalConfig(policy="stanley", routes=3, max_route_s=8.0, workers=1)
    one = evaluate_policy(cfg)
    two = evaluate_policy(EvalConfig(policy="stanley", routes=3, max_route_s=8.0, workers=2))
    assert [r["rmse_m"] for r in one["per_route"]] == [r["rmse_m"] for r in two["per_route"]]
    assert [r["town"] for r in one["per_route"]] == ["maple", "birch", "cedar"]
    assert one["seeds"] == [EVALUATION_SEED_BASE, EVALUATION_SEED_BASE + 2]
    lo, hi = one["ci95"]["rmse_m"]
    assert lo <= one["rmse_m"] <= hi
    assert one["departures_per_km"] == one["departures"] / one["distance_km"]


def test_bootstrap_interval_brackets_the_mean_and_narrows_with_data():
    rng = np.random.default_rng(0)
    small, big = rng.normal(1, 1, 10), rng.normal(1, 1, 1000)
    lo, hi = bootstrap_ci(small)
    lo2, hi2 = bootstrap_ci(big)
    assert lo < small.mean() < hi and lo2 < big.mean() < hi2 and hi2 - lo2 < hi - lo


def test_dead_time_wrapper_delays_commands():
    env = ActionDeadTime(LaneKeepingEnv(), 0.1)  # 3 control periods at 30 Hz
    env.reset(seed=0)
    seen = [env.step(np.array([0.5, 0.3]))[4]["steering"] for _ in range(5)]
    assert seen == [0.0, 0.0, 0.0, 0.5, 0.5]


def test_random_perturbation_mixes_in_bounded_noise():
    env = RandomActionPerturbation(LaneKeepingEnv(), 0.3, seed=1)
    env.reset(seed=0)
    s = [env.step(np.array([1.0, 0.2]))[4]["steering"] for _ in range(20)]
    assert all(0.4 - 1e-6 <= v <= 1.0 for v in s) and len(set(s)) > 5


def test_image_ablations_take_away_the_image_or_the_kinematics_and_nothing_else(capsys):
    base = LaneKeepingEnv(observation="image", width=32, height=32)
    obs, _ = base.reset(seed=3)
    seen = {}
    for image in ("camera", "black", "shuffled"):
        env = ImageAblation(LaneKeepingEnv(observation="image", width=32, height=32), image, seed=7)
        seen[image] = env.reset(seed=3)[0]
        assert np.array_equal(seen[image]["kinematics"], obs["kinematics"])
    assert np.array_equal(seen["camera"]["image"], obs["image"])
    assert not seen["black"]["image"].any()
    shuffled, pixels = seen["shuffled"]["image"].reshape(-1, 3), obs["image"].reshape(-1, 3)
    assert not np.array_equal(shuffled, pixels)  # the same pixels, elsewhere
    assert np.array_equal(np.sort(shuffled, axis=0), np.sort(pixels, axis=0))
    hidden = ImageAblation(LaneKeepingEnv(observation="image", width=32, height=32), hide_kinematics=True)
    o = hidden.reset(seed=3)[0]
    assert o["kinematics"][0] == obs["kinematics"][0] and not o["kinematics"][1:].any()
    assert np.array_equal(o["image"], obs["image"])
    with pytest.raises(ValueError, match="image observation"):
        ImageAblation(LaneKeepingEnv(), "black")
    assert main(["eval", "stanley", "--routes", "1", "--image", "black"]) == 2
    assert "apply to image policies" in capsys.readouterr().err
    assert main(["eval", "ar-cadpg", "--routes", "1", "--image", "grey"]) == 2
    assert "image must be one of" in capsys.readouterr().err


def test_eval_cli_json_and_errors(capsys):
    assert main(["eval", "pure-pursuit", "--routes", "2", "--max-route-s", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("policy", "routes", "friction", "snow", "rmse_m", "nrmse", "std_m", "ci95", "departures_per_km",
                "completion"):
        assert key in out
    assert out["friction"] == 0.5 and out["routes"] == 2 and "per_route" not in out
    assert main(["eval", "no-such-policy", "--routes", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_table_writes_markdown_json_and_figures(tmp_path):
    from snowlane.eval.table import TableConfig, make_table

    res = make_table(TableConfig(policies="stanley,pure-pursuit", routes=2, max_route_s=6.0, workers=1,
                                 out=str(tmp_path)))
    md = (tmp_path / "table.md").read_text()
    assert "| stanley |" in md and "| pure-pursuit |" in md and "900000000..900000001" in md
    data = json.loads((tmp_path / "table.json").read_text())
    assert set(data["results"]) == {"stanley", "pure-pursuit"}
    import cv2

    for f in ("table.png", "commands.png", "paths.png"):
        img = cv2.imread(str(tmp_path / f))
        assert img is not None and img.std() > 5, f
    assert res["figures"][0].endswith("table.png")


def test_sweep_figures_and_bad_sweep_name(tmp_path, capsys):
    from snowlane.eval.sweep import SweepConfig, run_sweeps

    res = run_sweeps(SweepConfig(sweeps="dead_time", policies="stanley", routes=1, max_route_s=4.0, workers=1,
                                 out=str(tmp_path)))
    assert res["figures"] == [str(tmp_path / "sweep_dead_time.png")]
    rows = json.loads((tmp_path / "sweep.json").read_text())["results"]["dead_time"]["stanley"]
    assert [r["value"] for r in rows] == [0.0, 0.05, 0.1, 0.15]
    assert main(["sweep", "--sweeps", "humidity"]) == 2
    assert "unknown sweep" in capsys.readouterr().err


def test_every_evaluation_route_can_be_recorded(tmp_path):
    from snowlane.logs.reader import read_session

    res = evaluate_policy(EvalConfig(policy="stanley", routes=2, max_route_s=3.0, workers=2, record=str(tmp_path)))
    for k in range(2):
        s = read_session(tmp_path / f"route_{k:03d}.mcap", frames=False)
        assert sum(len(e) for e in s.episodes) == res["per_route"][k]["steps"]
        assert (tmp_path / f"route_{k:03d}.rrd").exists() and (tmp_path / f"route_{k:03d}.truth.mcap").exists()


@pytest.mark.slow
def test_perceived_episodes_record_the_perceived_centreline(tmp_path):
    from snowlane.logs.reader import read_session
    from snowlane.logs.rerun_log import rrd_entities

    res = evaluate_policy(EvalConfig(policy="stanley", routes=1, max_route_s=1.0, workers=1, inputs="perceived",
                                     record=str(tmp_path)))
    steps = res["per_route"][0]["steps"]
    rows = rrd_entities(tmp_path / "route_000.rrd")
    assert rows["/camera/centerline_perceived"] == rows["/camera/desnowed"] == steps
    s = read_session(tmp_path / "route_000.mcap", frames=False)
    assert not np.allclose(s.episodes[0].inputs[:, 3:], 0.0)  # the perceived cubic, as the policy got it


def test_several_checkpoints_get_intervals_over_training_seeds(capsys):
    from snowlane.eval.protocol import t_interval

    lo, hi = t_interval([1.0, 2.0, 3.0])
    assert (lo, hi) == pytest.approx((2.0 - 4.303 / 3 ** 0.5, 2.0 + 4.303 / 3 ** 0.5))
    assert main(["eval", "stanley,pure-pursuit", "--routes", "2", "--max-route-s", "4", "--workers", "1",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    parts = res["per_checkpoint"]
    assert [p["policy"] for p in parts] == ["stanley", "pure-pursuit"] and res["routes"] == 4
    assert res["rmse_m"] == pytest.approx(np.mean([p["rmse_m"] for p in parts]))
    lo, hi = res["ci95_training_seeds"]["rmse_m"]
    assert lo <= res["rmse_m"] <= hi


@pytest.mark.slow
def test_perceived_inputs_run_state_and_image_policies(capsys):
    assert main(["eval", "stanley", "--routes", "1", "--max-route-s", "2", "--inputs", "perceived", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["inputs"] == "perceived" and res["routes"] == 1
    assert main(["eval", "ar-cadpg", "--routes", "1", "--max-route-s", "2", "--inputs", "perceived", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["routes"] == 1
    # AR-CADPG on the car's inputs: its image at its own size, d and phi from the perception pipeline
    env = LaneKeepingEnv(observation="image", width=64, height=64, perceived_kinematics=True, town="alder")
    obs, info = env.reset(seed=EVALUATION_SEED_BASE)
    assert obs["image"].shape == (64, 64, 3) and env.cam.width == env.pipeline.input_hw[1]
    assert obs["kinematics"][1] == np.float32(info["perceived_lateral_m"])
    assert obs["kinematics"][1] != np.float32(info["lateral_error_m"])
    env.close()


def test_stalls_count_as_failures_beside_departures():
    from snowlane.eval.protocol import aggregate, format_table

    def route(k, event, metres):
        return {"route": k, "rmse_m": 0.02, "nrmse": 0.05, "std_m": 0.01, "completion": 0.5, "mean_speed_mps": 1.0,
                "steering_smoothness": 0.1, "distance_m": metres, "departure": int(event == "departure"),
                "departure_at_junction": 0, "collision": int(event == "collision"), "stall": int(event == "stall"),
                "event": event}

    out = aggregate(EvalConfig(policy="stanley", routes=4), [route(0, "departure", 200.0), route(1, "stall", 300.0),
                                                            route(2, "stall", 100.0), route(3, "goal", 400.0)])
    assert (out["departures"], out["stalls"], out["collisions"], out["failures"]) == (1, 2, 0, 3)
    assert out["stalls_per_km"] == pytest.approx(2.0) and out["failures_per_km"] == pytest.approx(3.0)
    assert out["departures_per_km"] == pytest.approx(1.0)
    text = format_table(out)
    assert "stalls" in text and "3.00 per km" in text


def test_a_controller_object_runs_the_same_protocol_as_its_name():
    from snowlane.agents.registry import make_policy
    from snowlane.eval.protocol import evaluate_controller

    cfg = EvalConfig(policy="stanley", routes=2, max_route_s=5.0, workers=1)
    by_name, by_object = evaluate_policy(cfg), evaluate_controller(cfg, make_policy("stanley"))
    assert [r["rmse_m"] for r in by_object["per_route"]] == [r["rmse_m"] for r in by_name["per_route"]]
    assert by_object["seeds"] == by_name["seeds"] == [EVALUATION_SEED_BASE, EVALUATION_SEED_BASE + 1]


def test_the_car_stack_drives_the_protocols_routes_and_stops_where_each_ends():
    """--inputs car: route k is an in-process HIL session on the protocol's route k (same town and route as the
    env's), stopped at the route's end."""
    from snowlane.experiment.car_eval import car_route

    cfg = EvalConfig(policy="stanley", routes=1, max_route_s=3.0, workers=1, inputs="car")
    env_row = evaluate_policy(EvalConfig(policy="stanley", routes=1, max_route_s=3.0, workers=1))["per_route"][0]
    row = car_route(cfg, 0)
    assert (row["town"], row["seed"]) == (env_row["town"], env_row["seed"])
    assert row["route_length_m"] == pytest.approx(env_row["route_length_m"])  # the same route
    assert row["event"] == "time-limit" and row["steps"] == 90 and row["distance_m"] > 1.0
    assert row["rmse_m"] < 0.05
    parked = car_route(EvalConfig(policy="none", routes=1, max_route_s=20.0, workers=1, inputs="car"), 0)
    assert parked["event"] == "stall" and parked["stall"] == 1 and parked["steps"] < 300  # stopped at the stall
    assert main(["eval", "stanley", "--inputs", "car", "--routes", "1", "--max-route-s", "1", "--workers", "1",
                 "--json"]) == 0
    assert main(["eval", "stanley", "--inputs", "car", "--routes", "1", "--test-alpha", "0.1"]) == 2
    for bad in ({"test_alpha": 0.1}, {"record": "runs/x"}, {"dead_time_s": 0.1}, {"image": "black"}):
        with pytest.raises(ValueError, match="--inputs car"):
            EvalConfig(inputs="car", **bad).validate()
