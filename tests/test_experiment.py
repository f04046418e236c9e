"""snowlane transfer experiment: the grid of cells, the gap closed, the table and the figure."""

import dataclasses
import json
from pathlib import Path

import pytest

from snowlane.cli import main
from snowlane.experiment.transfer import ExperimentConfig, run_experiment, summarise, t_interval


@pytest.mark.parametrize("driver", ["policy", "manual"])
def test_a_tiny_grid_runs_end_to_end(tmp_path, driver):
    # a route long enough that the sim policy drives clearly worse in the reality than in the twin (over 3 s
    # the two RMSEs are within a few mm, either way round, and the gap closed is then undefined: nan)
    cfg = ExperimentConfig(reality="random:7", policy="ddpg", method="offline", baselines=False, minutes="0.15",
                           seeds=1, routes=1, max_route_s=8.0, steps=30, out=str(tmp_path), progress=False,
                           driver=driver)
    r = run_experiment(cfg)
    rows = {x["row"]: x for x in r["rows"]}
    assert set(rows) == {"zero-shot", "twin (ideal)", "offline"}
    assert rows["zero-shot"]["gap_closed"] == 0.0 and rows["twin (ideal)"]["gap_closed"] == 1.0
    assert rows["offline"]["minutes"] == 0.15 and rows["offline"]["seeds"] == 1
    saved = json.loads((tmp_path / "experiment.json").read_text())
    assert all("gap_closed" in x for x in saved["rows"])
    assert (tmp_path / "gap_closed.png").stat().st_size > 0
    assert (tmp_path / "cells" / "ddpg-offline-m0.15-s0" / "policy.pt").exists()
    recorded = tmp_path / "data" / ("manual-s0" if driver == "manual" else "ddpg-s0") / "session-000" / "session.mcap"
    assert recorded.exists()  # who drove: the policy, or the (emulated) person
    again = run_experiment(dataclasses.replace(cfg, workers=2))  # the same grid: every cell read back, none recomputed
    assert all(c["cached"] for c in again["cells"])
    assert json.dumps(again["rows"], default=float) == json.dumps(r["rows"], default=float)  # NaN-safe equality


def test_a_cell_is_recomputed_only_when_what_it_depends_on_changes(monkeypatch, tmp_path):
    import snowlane.experiment.transfer as tx

    calls = []

    def compute(cell, folder):
        calls.append(cell["row"])
        return {"rmse_m": 0.01 * len(calls), "wall_s": 1.0}

    monkeypatch.setattr(tx, "_compute_cell", compute)
    base = dataclasses.asdict(ExperimentConfig(out=str(tmp_path)))
    cell = {"config": base, "policy": "ar-rdpg", "row": "twin", "minutes": 5.0, "seed": 0, "data": "d"}
    first = tx.run_cell(cell)
    assert tx.run_cell(cell) == {**first, "cached": True} and calls == ["twin"]
    # a wider grid around the same cell (more minutes, seeds, methods, workers) reads it back
    wider = {**cell, "config": {**base, "minutes": "1,2,5", "seeds": 5, "method": "twin,hybrid", "workers": 2}}
    assert tx.run_cell(wider)["rmse_m"] == first["rmse_m"] and len(calls) == 1
    # what the cell computes from does not: the scoring routes, the fine-tuning steps, its data
    for changed in ({**cell, "config": {**base, "routes": 3}}, {**cell, "config": {**base, "steps": 10}},
                    {**cell, "data": "other"}):
        assert "cached" not in tx.run_cell(changed)
    assert len(calls) == 4
    (tx.cell_folder(cell) / "result.json").write_text("{not json")  # a damaged store is recomputed, not fatal
    assert "cached" not in tx.run_cell(cell) and len(calls) == 5
    # a store written before a setting existed reads as what the code computed then (keep_by: the reward), only as that
    by_reward = {**cell, "config": {**base, "keep_by": "reward"}}
    tx.run_cell(by_reward)
    stored = tx.cell_folder(cell) / "result.json"
    old = json.loads(stored.read_text())
    del old["fingerprint"]["config"]["keep_by"]
    stored.write_text(json.dumps(old))
    assert tx.run_cell(by_reward)["cached"] and len(calls) == 6
    assert "cached" not in tx.run_cell({**cell, "config": {**base, "keep_by": "lateral"}}) and len(calls) == 7
    assert tx.cell_folder(cell).name == "ar-rdpg-twin-m5-s0"
    assert tx.cell_folder({**cell, "row": "twin (ideal)", "minutes": 0.0, "seed": -1}).name == "ar-rdpg-twin-(ideal)"


def test_a_file_replaced_under_the_same_name_is_a_new_cell(monkeypatch, tmp_path):
    import shutil

    import snowlane.experiment.transfer as tx
    from snowlane.agents.registry import checkpoint_path

    monkeypatch.setattr(tx, "_compute_cell", lambda cell, folder: {"rmse_m": 0.05, "wall_s": 1.0})
    pol = tmp_path / "mine.pt"
    shutil.copy(checkpoint_path("ddpg"), pol)
    drive = tmp_path / "rec" / "session-000" / "session.mcap"
    drive.parent.mkdir(parents=True)
    drive.write_bytes(b"a drive")
    drive.with_name("session.truth.mcap").write_bytes(b"its truth")
    cfg = ExperimentConfig(out=str(tmp_path / "tx"), policy=str(pol), method="twin", minutes="5", seeds=1)

    def cells():
        return {c["row"]: c for c in tx._cells(cfg, {(str(pol), 0): str(drive.parent.parent)})}

    assert set(cells()) == {"zero-shot", "twin (ideal)", "twin", "offline-scratch", "bc-scratch"}
    for c in cells().values():
        assert "cached" not in tx.run_cell(c)
    assert all(tx.run_cell(c).get("cached") for c in cells().values())
    drive.with_name("session.truth.mcap").write_bytes(b"another truth")  # the truth is not the data
    assert tx.run_cell(cells()["twin"]).get("cached")
    drive.write_bytes(b"another drive")  # new data under the old name: the cells that learn from it
    assert "cached" not in tx.run_cell(cells()["twin"]) and tx.run_cell(cells()["zero-shot"])["cached"]
    pol.write_bytes(checkpoint_path("ar-ddpg").read_bytes())  # another policy under the same name: every cell
    assert not any(tx.run_cell(c).get("cached") for c in cells().values())


def test_a_recording_folder_is_reused_only_for_what_it_holds(monkeypatch, tmp_path):
    import snowlane.experiment.transfer as tx

    made = []

    def fake_record(rc):
        made.append(rc.minutes)
        (Path(rc.out) / "session-000").mkdir(parents=True)
        (Path(rc.out) / "session-000" / "session.mcap").write_bytes(b"drive")

    monkeypatch.setattr(tx, "record", fake_record)
    cfg = ExperimentConfig(out=str(tmp_path), reality="jetracer-tatami", policy="ddpg")
    folder = tx._record(cfg, "ddpg", 0, 5.0)
    assert tx._record(cfg, "ddpg", 0, 2.0) == folder and made == [5.0]  # fewer minutes: the same drives, capped
    with pytest.raises(ValueError, match="5.0 minutes of driving .this grid needs 10"):
        tx._record(cfg, "ddpg", 0, 10.0)
    with pytest.raises(ValueError, match="reality 'jetracer-tatami' .this grid: 'random:3'"):
        tx._record(dataclasses.replace(cfg, reality="random:3"), "ddpg", 0, 5.0)
    assert made == [5.0] and (Path(folder) / "session-000" / "session.mcap").read_bytes() == b"drive"  # nothing lost


def test_the_gap_closed_and_its_interval_over_seeds():
    cells = [{"policy": "p", "row": "zero-shot", "minutes": 0.0, "rmse_m": 0.10, "rmse_ci95": [0.1, 0.1],
              "departures_per_km": 5.0, "completion": 0.5, "wall_s": 1.0},
             {"policy": "p", "row": "twin (ideal)", "minutes": 0.0, "rmse_m": 0.02, "rmse_ci95": [0.02, 0.02],
              "departures_per_km": 0.0, "completion": 1.0, "wall_s": 1.0}]
    cells += [{"policy": "p", "row": "hybrid", "minutes": 5.0, "rmse_m": e, "rmse_ci95": [e, e], "departures_per_km": 1.0,
               "completion": 0.9, "wall_s": 1.0} for e in (0.04, 0.06, 0.05)]
    row = next(x for x in summarise(cells) if x["row"] == "hybrid")
    assert row["gap_closed"] == pytest.approx(0.625)  # (0.10 - 0.05) / (0.10 - 0.02)
    lo, hi = row["gap_closed_ci95"]
    assert lo < 0.625 < hi and hi - lo == pytest.approx(2 * 4.303 * 0.125 / 3 ** 0.5, rel=1e-3)
    assert t_interval([1.0]) == [1.0, 1.0]


def test_bad_experiment_arguments_are_named(capsys):
    assert main(["transfer", "experiment", "--method", "magic"]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert main(["transfer", "experiment", "--minutes", "1,x"]) == 2
    assert "minutes must be" in capsys.readouterr().err
    assert main(["transfer", "experiment", "--policy", "nope"]) == 2
    assert "no such shipped policy" in capsys.readouterr().err
    assert main(["transfer", "experiment", "--driver", "ghost"]) == 2
    assert "driver must be" in capsys.readouterr().err
    assert main(["transfer", "experiment", "--fine-tune-inputs", "dreams"]) == 2
    assert "fine_tune_inputs must be one of" in capsys.readouterr().err
    assert main(["transfer", "experiment", "--keep-by", "luck"]) == 2
    assert "keep_by must be one of" in capsys.readouterr().err


@pytest.mark.slow
def test_the_same_cells_run_on_a_local_ray_cluster(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is the optional 'cluster' extra: pip install 'snowlane[cluster]'")
    from snowlane.experiment.transfer import _cells, _map, run_cell

    # a route long enough that the sim policy drives clearly worse in the reality than in the twin (over 3 s
    # the two RMSEs are within a few mm, either way round, and the gap closed is then undefined: nan)
    cfg = ExperimentConfig(reality="random:7", policy="ddpg", method="offline", baselines=False, minutes="0.15",
                           seeds=1, routes=1, max_route_s=8.0, steps=30, out=str(tmp_path), progress=False, ray="local")
    cells = [c for c in _cells(cfg, {("ddpg", 0): ""}) if c["row"] in ("zero-shot", "twin (ideal)")]
    try:
        remote = _map(cfg, cells, print)
    finally:
        ray.shutdown()
    local = [run_cell(c) for c in cells]
    assert [r["rmse_m"] for r in remote] == [r["rmse_m"] for r in local]  # the same cells, the same numbers


def test_every_row_is_scored_with_the_pipeline_the_car_recorded_and_fine_tuned_with(monkeypatch, tmp_path):
    """No desnowing in the scores, as in the recordings, the fine-tuning and 'fine-tune perception' (which adapts the
    DCNN on raw frames): a score through the desnowing net would feed adapted weights frames they never saw."""
    from snowlane.experiment import transfer as tx

    seen = []
    monkeypatch.setattr(tx, "evaluate", lambda c: seen.append(c) or {
        "rmse_m": 0.1, "departures": 0, "departures_per_km": 0.0, "completion": 1.0, "distance_km": 0.1,
        "mean_speed_mps": 1.0, "ci95": {"rmse_m": [0.1, 0.1]}})
    monkeypatch.setattr(tx, "record", lambda c: seen.append(c))
    cfg = ExperimentConfig(reality="random:7", policy="ddpg", centerline_weights="adapted.pt", out=str(tmp_path))
    tx._record(cfg, "ddpg", 0, 0.1)
    tx._score(cfg, "ddpg", cfg.reality)
    tx._score(cfg, "ddpg", "twin", adapted=False)
    assert [type(c).__name__ for c in seen] == ["RecordConfig", "EvalConfig", "EvalConfig"]
    assert [c.desnow for c in seen] == [False, False, False]
    assert seen[1].centerline_weights == "adapted.pt" and seen[2].centerline_weights == ""


def test_the_experiment_scores_on_the_car_stack_when_asked(capsys):
    from dataclasses import replace

    from snowlane.eval.protocol import EvalConfig, evaluate_policy
    from snowlane.experiment.car_eval import evaluate_on_car
    from snowlane.experiment.transfer import _score

    assert main(["transfer", "experiment", "--inputs", "modelled"]) == 2
    assert "inputs must be one of" in capsys.readouterr().err
    car = _score(ExperimentConfig(routes=1, max_route_s=2.0, inputs="car"), "stanley", "twin", adapted=False)
    same = EvalConfig(policy="stanley", routes=1, max_route_s=2.0, reality="twin", workers=1, desnow=False)
    assert car["rmse_m"] == evaluate_on_car(replace(same, inputs="car"))["rmse_m"]
    assert car["rmse_m"] != evaluate_policy(replace(same, inputs="perceived+map"))["rmse_m"]  # not the env's drive


def test_the_stored_cells_of_grids_run_into_one_folder_read_as_one_table(monkeypatch, tmp_path, capsys):
    import snowlane.experiment.transfer as tx

    rmse = {"zero-shot": 0.10, "twin (ideal)": 0.02, "twin": 0.06, "hybrid": 0.04}
    monkeypatch.setattr(tx, "_compute_cell", lambda cell, folder: {
        "rmse_m": rmse[cell["row"]] + 0.001 * max(cell["seed"], 0), "rmse_ci95": [0.0, 1.0], "departures_per_km": 1.0,
        "completion": 0.9, "wall_s": 2.0})
    conf = dataclasses.asdict(ExperimentConfig(out=str(tmp_path)))
    base = {"config": conf, "policy": "ar-rdpg", "minutes": 0.0, "seed": -1}
    first = [{**base, "row": "zero-shot"}, {**base, "row": "twin (ideal)"}] + \
        [{**base, "row": "twin", "minutes": m, "seed": s, "data": "d"} for m in (1.0, 5.0) for s in (0, 1)]
    second = [{**base, "row": "hybrid", "minutes": 5.0, "seed": s, "data": "d"} for s in (0, 1)]  # another grid, later
    for c in [*second, *first]:
        tx.run_cell(c)
    table = tx.stored_table(str(tmp_path))
    rows = [(r["row"], r["minutes"], r["seeds"]) for r in table["rows"]]
    assert rows == [("zero-shot", 0, 1), ("twin (ideal)", 0, 1), ("twin", 1, 2), ("twin", 5, 2), ("hybrid", 5, 2)]
    hybrid = table["rows"][-1]
    assert hybrid["gap_closed"] == pytest.approx((0.10 - 0.0405) / (0.10 - 0.02))  # seeds' mean RMSE 0.0405
    assert (tmp_path / "gap_closed.png").stat().st_size > 0
    assert main(["transfer", "table", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "8 stored cells" in text and "undefined (no gap)" in text and "nan" not in text  # departures: no gap
    assert main(["transfer", "table", str(tmp_path), "--json"]) == 0  # strict JSON: no NaN for jq to choke on
    printed = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"{c} in --json output"))
    assert [r["gap_closed_departures"] for r in printed["rows"]] == [None] * 5
    assert printed["rows"][-1]["gap_closed"] == pytest.approx(hybrid["gap_closed"])
    # a cell of the same policy scored otherwise is named, not averaged in
    tx.run_cell({**second[0], "seed": 2, "config": {**conf, "routes": 3}})
    with pytest.raises(ValueError, match="different routes"):
        tx.stored_table(str(tmp_path))
    assert main(["transfer", "table", str(tmp_path / "none")]) == 2 and "no stored cells" in capsys.readouterr().err
