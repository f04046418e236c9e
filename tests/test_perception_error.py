"""The car's perception error model: fitted without truth, played into a twin that observes the truth."""

import json
import math

import numpy as np
import pytest

from snowlane.perception.centerline import pose_from_coefficients
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.perception_error import _V, _V_INV, ModelledPerception, PerceptionErrorModel
from snowlane.transfer.perception_error import fit_error_model, fit_errors

TRUE = PerceptionErrorModel(
    mean_m=(0.01, 0.0, -0.02, -0.05),
    gain=((-0.2, 0, 0, 0), (0, -0.1, 0, 0), (0, 0, 0.0, 0), (0, 0, 0, 0.3)),
    cov_m2=((4e-4, 2e-4, 1e-4, 0), (2e-4, 9e-4, 4e-4, 2e-4), (1e-4, 4e-4, 4e-3, 2e-3), (0, 2e-4, 2e-3, 1e-2)),
    rho=0.8)


def _simulate(model, n, seed=0):
    """Errors and truths at the model's points, as a perception following ``model`` makes them."""
    rng = np.random.default_rng(seed)
    proc = model.process(seed)
    truth = np.zeros((n, 4))  # a car that wanders about the centre (AR(1), 5 cm)
    for t in range(1, n):
        truth[t] = 0.98 * truth[t - 1] + rng.normal(0, 0.05 * math.sqrt(1 - 0.98 ** 2), 4)
    coef = truth @ _V_INV
    seen = np.array([proc.perturb(c) for c in coef])
    return seen @ _V - truth, truth


def test_the_fit_recovers_a_known_model():
    e, y = _simulate(TRUE, 20_000)
    pairs = np.stack([np.arange(len(e) - 1), np.arange(1, len(e))], 1)
    fit = fit_errors(e, y, pairs, ridge=0.0)
    np.testing.assert_allclose(fit.mean_m, TRUE.mean_m, atol=0.005)
    np.testing.assert_allclose(np.diag(fit.gain), np.diag(TRUE.gain), atol=0.06)
    np.testing.assert_allclose(fit.stationary_rms_m(), TRUE.stationary_rms_m(), rtol=0.1)
    assert abs(fit.rho - TRUE.rho) < 0.03
    # without pairs there is no correlation to measure
    assert fit_errors(e, y, np.zeros((0, 2), int)).rho == 0.0


def test_label_noise_is_not_read_as_a_gain():
    """Labels with 3 cm of white noise: plain least squares finds a strongly negative gain where the truth varies
    little; told the labels' noise, the fit recovers the model's gain, noise and correlation."""
    e, y = _simulate(TRUE, 20_000)
    n = np.random.default_rng(1).normal(0, 0.03, y.shape)
    pairs = np.stack([np.arange(len(e) - 1), np.arange(1, len(e))], 1)
    plain = fit_errors(e - n, y + n, pairs, ridge=0.0)
    fixed = fit_errors(e - n, y + n, pairs, ridge=0.0, label_noise_cov=np.eye(4) * 0.03 ** 2)
    assert np.diag(plain.gain)[0] < np.diag(TRUE.gain)[0] - 0.15
    np.testing.assert_allclose(np.diag(fixed.gain), np.diag(TRUE.gain), atol=0.06)
    np.testing.assert_allclose(fixed.stationary_rms_m(), TRUE.stationary_rms_m(), rtol=0.15)
    assert abs(fixed.rho - TRUE.rho) < 0.05


def test_the_process_has_the_model_statistics_and_repeats_by_seed():
    zero = PerceptionErrorModel((0.0,) * 4, ((0.0,) * 4,) * 4, TRUE.cov_m2, TRUE.rho)
    proc = zero.process(3)
    r = np.array([proc.perturb(np.zeros(4)) @ _V for _ in range(30_000)])
    np.testing.assert_allclose(np.sqrt(r.var(0)), zero.stationary_rms_m(), rtol=0.1)
    lag = np.mean([np.corrcoef(r[:-1, k], r[1:, k])[0, 1] for k in range(4)])
    assert abs(lag - TRUE.rho) < 0.03
    a = [zero.process(7).perturb(np.zeros(4)) for _ in range(3)]
    assert np.array_equal(a[0], a[1])
    assert not np.array_equal(zero.process(8).perturb(np.zeros(4)), a[0])


def _env(model):
    env = LaneKeepingEnv(observation="state", town="maple", map_in_junctions=True, max_episode_s=5.0)
    return ModelledPerception(env, model)


def test_the_twin_sees_what_the_model_says():
    """A pure 5 cm bias to the left at every point: c0 reads 5 cm more, d 5 cm less (the car seems right of centre);
    inside junctions the map's inputs pass unchanged; the truth the reward uses is untouched."""
    bias = PerceptionErrorModel((0.05,) * 4, ((0.0,) * 4,) * 4, ((0.0,) * 4,) * 4, 0.0)
    env = _env(bias)
    obs, info = env.reset(seed=11)
    base = env.unwrapped
    seen_outside = 0
    for _ in range(150):
        c = base.coefficients()
        d_true, _ = pose_from_coefficients(c)
        if base._in_junction():
            np.testing.assert_allclose(obs[3:], c, atol=1e-6)
        else:
            seen_outside += 1
            np.testing.assert_allclose(obs[3], c[0] + 0.05, atol=1e-5)
            np.testing.assert_allclose(obs[4:], c[1:], atol=1e-5)
            d_seen, _ = pose_from_coefficients(c + [0.05, 0, 0, 0])
            assert obs[0] == pytest.approx(info["lateral_error_m"] + d_seen - d_true, abs=1e-5)
            assert obs[0] < info["lateral_error_m"] - 0.04
        obs, _, term, trunc, info = env.step(np.array([0.0, 0.3], np.float32))
        if term or trunc:
            break
    assert seen_outside > 50
    env.close()


def test_a_noisy_model_repeats_per_seed_and_differs_between_seeds():
    def run(seed):
        env = _env(TRUE)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(20):
            out.append(env.step(np.array([0.0, 0.3], np.float32))[0])
        env.close()
        return np.array(out)

    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a, b) and not np.allclose(a[:, 0], c[:, 0])


def test_a_perceiving_env_is_refused():
    env = LaneKeepingEnv(observation="perceived", town="maple", desnow=False)
    with pytest.raises(ValueError, match="observes the truth"):
        ModelledPerception(env, TRUE)
    env.close()


def test_bad_model_files_name_what_is_wrong(tmp_path):
    p = tmp_path / "m.json"
    TRUE.save(p)
    assert PerceptionErrorModel.load(p) == PerceptionErrorModel.load(p)
    raw = json.loads(p.read_text())
    for change, msg in (({"rho": 1.0}, "rho"), ({"cov_m2": [[-1, 0, 0, 0]] + [[0] * 4] * 3}, "semi-definite"),
                        ({"gain": [[0, 0]]}, "shapes"), ({"extra": 1}, "extra"), ({"schema": 9}, "not a perception")):
        p.write_text(json.dumps({**raw, **change}))
        with pytest.raises(ValueError, match=msg):
            PerceptionErrorModel.load(p)
    p.write_bytes(b"\x00\xff")
    with pytest.raises(ValueError, match="cannot read"):
        PerceptionErrorModel.load(p)


@pytest.mark.slow
def test_fitted_on_recorded_frames_without_truth(tmp_path, monkeypatch):
    """On a recording of the twin in light snow with every marking, fitted without opening a truth file: the
    hindsight labels see the shipped DCNN's far-field error on curves (measured: 2.4 cm at 0 m, 11.9 cm at 1 m; the
    truth, over every frame, 2.5 and 38.5 cm), the labeller's own labels, on the straight stretches they accept,
    almost none of it (1.5 cm at 1 m)."""
    from snowlane.hil.record import RecordConfig, record
    from snowlane.logs import reader

    record(RecordConfig(reality="twin", manual=True, minutes=0.5, out=str(tmp_path), snow="light", hidden_markers=0,
                        desnow=False, seed=5, rrd=False, progress=False))

    def no_truth(*a, **k):
        raise AssertionError("the fit opened a truth file")

    monkeypatch.setattr(reader, "read_truth", no_truth)
    model, report = fit_error_model([tmp_path], every=1)
    assert report["label_source"] == "hindsight"
    assert report["frames_labelled"] > 300 and model.pairs > 100
    rms = list(report["error_rms_m"].values())
    assert rms[0] < 0.05 and 0.06 < rms[-1] < 0.3 and rms == sorted(rms), report  # grows with the distance ahead
    assert 0.2 < model.rho < 1.0  # errors persist from frame to frame
    assert math.isclose(model.frame_dt_s, 1 / 30, rel_tol=0.05)
    _, own = fit_error_model([tmp_path], every=1, labels="labeller")
    assert own["error_rms_m"]["1.00"] < rms[-1] / 3
    with pytest.raises(ValueError, match="labels must be one of"):
        fit_error_model([tmp_path], labels="truth")


def test_eval_drives_against_the_modelled_perception(tmp_path):
    """`eval --inputs modelled`: a perception that reads the car 8 cm right of where it is makes Stanley drive
    8 cm left of the centre; a zero model drives as on the truth."""
    from snowlane.eval.protocol import EvalConfig, evaluate_policy

    zero, biased = tmp_path / "zero.json", tmp_path / "biased.json"
    PerceptionErrorModel((0.0,) * 4, ((0.0,) * 4,) * 4, ((0.0,) * 4,) * 4, 0.0).save(zero)
    PerceptionErrorModel((0.08,) * 4, ((0.0,) * 4,) * 4, ((0.0,) * 4,) * 4, 0.0).save(biased)
    common = dict(policy="stanley", routes=2, towns="maple", max_route_s=10.0, workers=1)
    truth = evaluate_policy(EvalConfig(**common))
    same = evaluate_policy(EvalConfig(**common, inputs="modelled", perception_error=str(zero)))
    off = evaluate_policy(EvalConfig(**common, inputs="modelled", perception_error=str(biased)))
    assert same["rmse_m"] == pytest.approx(truth["rmse_m"], rel=0.02)
    assert off["rmse_m"] > truth["rmse_m"] + 0.025  # measured: 2.4 -> 5.8 cm (the first metres start centred)
    with pytest.raises(ValueError, match="perception-error"):
        EvalConfig(**common, inputs="modelled").validate()


def test_the_command_names_what_is_missing(tmp_path, capsys):
    from snowlane.cli import main

    assert main(["perception", "error", str(tmp_path), "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err
    assert "snowlane perception error: error:" in err and str(tmp_path) in err
    assert main(["perception", "error", str(tmp_path), "--out", str(tmp_path / "m.json"), "--minutes", "nan"]) == 2
    assert "--minutes" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()
