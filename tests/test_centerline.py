import json
import math

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from snowlane.cli import main
from snowlane.perception.centerline import (
    SHIPPED_WEIGHTS,
    CenterlineNet,
    lateral_offsets,
    load_centerline,
    load_split,
    pose_from_coefficients,
    predict,
    scores,
)
from snowlane.perception.desnow import flops
from snowlane.perception.pipeline import PerceptionPipeline
from snowlane.sim.env import LaneKeepingEnv


def test_pose_and_offsets_from_coefficients():
    d, phi = pose_from_coefficients([-0.05, 0.0, 0.0, 0.0])  # centreline 5 cm to the right: car is left of it
    assert d == pytest.approx(0.05) and phi == pytest.approx(0.0)
    d, phi = pose_from_coefficients([0.0, math.tan(0.1), 0.0, 0.0])  # lane turns left of the car's heading
    assert d == pytest.approx(0.0) and phi == pytest.approx(-0.1)
    off = lateral_offsets(np.array([[0.01, 0.1, 0.5, -0.2]]))
    assert off[0] == pytest.approx([0.01, 0.01 + 0.05 + 0.125 - 0.025, 0.01 + 0.1 + 0.5 - 0.2])


def test_network_shape_budget_and_standardisation():
    m = CenterlineNet()
    assert sum(p.numel() for p in m.parameters()) < 500_000 and flops(m, 128) < 2e8
    m.label_mean.copy_(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    m.label_std.copy_(torch.tensor([0.5, 0.5, 0.5, 0.5]))
    m.eval()
    x = torch.rand(3, 3, 128, 128)
    with torch.no_grad():
        assert torch.allclose(m(x), m.standardized(x) * 0.5 + torch.tensor([1.0, 2.0, 3.0, 4.0]))


def test_scores_rmse_on_hand_numbers():
    truth = np.zeros((4, 4))
    pred = np.zeros((4, 4))
    pred[:, 0] = [0.01, -0.01, 0.01, -0.01]
    s = scores(pred, truth)
    assert s["rmse"]["c0"] == pytest.approx(0.01) and s["rmse"]["c1"] == 0
    assert s["offset_rmse_m"]["0.5"] == pytest.approx(0.01) and s["frames"] == 4


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cl_ds")
    assert main(["perception", "dataset", "--snowy", "40", "--sunny", "40", "--per-episode", "5", "--size", "128",
                 "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_training_fits_its_data_and_writes_figures(small_dataset, tmp_path, capsys):
    capsys.readouterr()
    assert main(["perception", "train", "centerline", "--dataset", str(small_dataset), "--out", str(tmp_path),
                 "--inputs", "raw", "--steps", "150", "--batch", "16", "--eval-every", "50"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert (tmp_path / "centerline.pt").exists() and (tmp_path / "loss.png").exists()
    curve = json.loads((tmp_path / "curve.json").read_text())
    first, last = np.mean([r["loss"] for r in curve[:20]]), np.mean([r["loss"] for r in curve[-20:]])
    assert last < 0.5 * first
    images, coef, _ = load_split(small_dataset, "train")
    fitted = scores(predict(load_centerline(tmp_path / "centerline.pt"), images), coef)
    mean_only = scores(np.repeat(coef.mean(0, keepdims=True), len(coef), 0), coef)
    assert fitted["offset_rmse_m"]["0.5"] < 0.7 * mean_only["offset_rmse_m"]["0.5"]
    assert res["best_val_offset_rmse_m"] > 0


def test_training_with_moved_views_moves_half_of_each_batch_and_scores_moved_frames(small_dataset, tmp_path,
                                                                                   monkeypatch):
    import snowlane.perception.centerline as cl
    import snowlane.perception.views as pv

    calls, scored = [], []
    real_views, real_scores = pv.shifted_views, cl.scores

    def views(images, coef, dy, dyaw, camera=None):
        calls.append((len(images), float(np.abs(dy).max()), float(np.abs(dyaw).max())))
        return real_views(images, coef, dy, dyaw, camera)

    def counted(pred, truth, rows=None, seed=0):
        scored.append(len(truth))
        return real_scores(pred, truth, rows, seed)

    monkeypatch.setattr(pv, "shifted_views", views)
    monkeypatch.setattr(cl, "scores", counted)
    val = len(load_split(small_dataset, "val")[0])
    cl.train_centerline(cl.CenterlineTrainConfig(dataset=str(small_dataset), out=str(tmp_path), inputs="raw", steps=3,
                                                 batch=8, eval_every=3, shift_m=0.05, shift_yaw_rad=0.1),
                        progress=False)
    assert calls[0] == (val, pytest.approx(0.05, abs=0.02), pytest.approx(0.1, abs=0.05))  # the validation draw
    assert [c[0] for c in calls[1:]] == [4, 4, 4]  # half of each of the 3 batches
    assert all(c[1] <= 0.05 and c[2] <= 0.1 for c in calls)
    assert scored == [2 * val]  # scored as they are and moved
    with pytest.raises(ValueError, match="shift_m"):
        cl.CenterlineTrainConfig(shift_m=0.5).validate()


@pytest.mark.slow
def test_shipped_networks_on_an_unseen_town(small_dataset, tmp_path, capsys):
    assert SHIPPED_WEIGHTS.exists() and SHIPPED_WEIGHTS.stat().st_size < 5e6
    fig = tmp_path / "samples.png"
    assert main(["perception", "eval", "--dataset", str(small_dataset), "--json", "--figure", str(fig)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert fig.stat().st_size > 1000
    assert res["desnow"]["psnr_desnowed"] > res["desnow"]["psnr_snowy"]
    sunny = res["centerline"]["sunny"]["raw"]
    assert sunny["offset_rmse_m"]["0"] < 0.03 and sunny["offset_rmse_m"]["0.5"] < 0.04
    images, coef, _ = load_split(small_dataset, "test")
    mean_only = scores(np.zeros_like(coef), coef)  # "drive straight down the middle" guess
    assert sunny["offset_rmse_m"]["0.5"] < mean_only["offset_rmse_m"]["0.5"]
    snowy = res["centerline"]["snowy"]
    assert set(snowy) == {"raw", "desnowed"} and snowy["desnowed"]["frames"] > 0


@pytest.mark.slow
def test_perceived_observation_tracks_the_truth():
    pipe = PerceptionPipeline()
    env = LaneKeepingEnv(observation="perceived", town="alder", snow="light", pipeline=pipe)
    truth = LaneKeepingEnv(observation="state", town="alder", snow="light")
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    tobs, _ = truth.reset(seed=3)
    assert env.observation_space.contains(obs) and env.cam.width == pipe.input_hw[1]
    errs = []
    for _ in range(40):
        a = np.array([-(2.5 * tobs[3] + 1.2 * tobs[4]), 0.3], np.float32)
        obs, _, term, trunc, info = env.step(a)
        tobs, *_ = truth.step(a)
        assert obs[2] == pytest.approx(tobs[2], abs=1e-6)  # v is the speed sensor, not perception
        assert info["perceived_lateral_m"] == pytest.approx(float(obs[0]), abs=1e-6)
        errs.append(obs[0] - tobs[0])
        if term or trunc:
            break
    assert np.sqrt(np.mean(np.square(errs))) < 0.04
    env.close()
    truth.close()


def test_perception_rejects_bad_frames():
    pipe = PerceptionPipeline()
    with pytest.raises(ValueError, match="RGB uint8"):
        pipe(np.zeros((64, 64), np.uint8))
    out = pipe(np.zeros((96, 160, 3), np.uint8))  # any size is resized to the DCNN's input
    assert out.coefficients.shape == (4,) and out.desnowed.shape[:2] == pipe.input_hw


def test_bench_perception_prints_json(capsys):
    assert main(["bench", "perception", "--frames", "3"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["threads"] == 1 and res["pipeline_ms"]["p50"] > 0 and res["desnow_params"] > 0


@pytest.mark.slow
def test_map_in_junctions_serves_the_route_where_the_camera_cannot():
    pipe = PerceptionPipeline()
    env = LaneKeepingEnv(observation="perceived", town="alder", snow="none", pipeline=pipe, map_in_junctions=True)
    truth = LaneKeepingEnv(observation="state", town="alder", snow="none")
    obs, _ = env.reset(seed=5)
    tobs, _ = truth.reset(seed=5)
    inside = outside = 0
    for _ in range(240):
        a = np.array([-(2.5 * tobs[3] + 1.2 * tobs[4]), 0.3], np.float32)
        obs, _, term, trunc, _ = env.step(a)
        tobs, *_ = truth.step(a)
        if env._in_junction():
            inside += 1
            assert np.array_equal(obs, tobs)
        else:
            outside += 1
            assert not np.array_equal(obs, tobs)
        if term or trunc:
            break
    assert inside > 5 and outside > 5
