"""System identification from recordings (snowlane identify): accuracy against the emulated truth, fidelity,
the written profile, and bad input."""

import json

import numpy as np
import pytest
from conftest import synthetic_recording

from snowlane.cli import main
from snowlane.hil.record import RecordConfig, record_inprocess
from snowlane.logs.recorder import truth_path
from snowlane.sim.reality import load_profile
from snowlane.transfer.identify import IdentifyConfig, identify

MINUTES = 2.0


@pytest.fixture(scope="module")
def tatami(tmp_path_factory):
    """Two minutes of an emulated driver with the identification signal on jetracer-tatami; the truth file is
    deleted, so nothing below can have read it."""
    folder = tmp_path_factory.mktemp("tatami")
    cfg = RecordConfig(reality="jetracer-tatami", manual=True, excite=True, desnow=False, minutes=MINUTES, progress=False)
    row = record_inprocess(cfg.twin(0), cfg.car(0), folder / "session-000", rrd=False)  # identify reads the MCAP
    truth_path(row["recording"]).unlink()
    return folder


@pytest.fixture(scope="module")
def identified(tatami):
    return identify(tatami, IdentifyConfig(camera_minutes=0.0))


@pytest.mark.slow
def test_identification_recovers_the_tatami_car(identified):
    truth = load_profile("jetracer-tatami")
    e = identified.estimates
    assert identified.minutes == pytest.approx(MINUTES, abs=0.1)
    assert e["actuators.dead_time_s"].value == pytest.approx(truth.actuators.dead_time_s, abs=0.010)
    assert e["dynamics.max_steer_rad"].value == pytest.approx(truth.dynamics.max_steer_rad, rel=0.05)
    assert e["actuators.steering_offset"].value == pytest.approx(truth.actuators.steering_offset, abs=0.01)
    assert e["actuators.servo_tau_s"].value == pytest.approx(truth.actuators.servo_tau_s, rel=0.20)
    assert e["actuators.esc_tau_s"].value == pytest.approx(truth.actuators.esc_tau_s, rel=0.20)
    assert e["dynamics.max_speed_mps"].value == pytest.approx(truth.dynamics.max_speed_mps, rel=0.10)
    t265 = truth.t265
    assert e["t265.latency_s"].value == pytest.approx(t265.latency_s, abs=0.003)
    assert e["t265.position_noise_m"].value == pytest.approx(t265.position_noise_m, rel=0.15)
    assert e["t265.yaw_rate_noise"].value == pytest.approx(t265.yaw_rate_noise, rel=0.15)
    assert e["camera.jitter_s"].value == pytest.approx(truth.camera.jitter_s, rel=0.25)
    assert e["camera.drop_rate"].value == pytest.approx(truth.camera.drop_rate, abs=0.015)
    for est in e.values():  # every value comes with an interval around it and the minutes it used
        assert est.low <= est.value <= est.high and 0 < est.minutes <= MINUTES + 0.1
    # the servo's slew is too loose a fit to calibrate (the profile keeps the twin's: none), but it is reported as a
    # best guess whose range holds the truth, for fine-tuning to randomise over
    assert "actuators.servo_rate" in identified.not_identified and "actuators.servo_rate" not in e
    assert identified.profile.actuators.servo_rate == load_profile("twin").actuators.servo_rate
    lo, hi = identified.best_guesses["actuators.servo_rate"]["range"]
    assert lo <= truth.actuators.servo_rate <= hi, identified.best_guesses


@pytest.mark.slow
def test_the_bias_correction_moves_the_esc_lag_towards_the_truth(tatami, identified):
    """The plain output-error fit lands tatami's ESC lag ~25 % short (a model-structure bias: the same fit on a
    noise-free replay of the true car finds 0.092 s for 0.12); indirect inference on the calibrated twin's replay
    takes most of that out without touching the other fields."""
    plain = identify(tatami, IdentifyConfig(camera_minutes=0.0, bias_steps=0))
    truth = load_profile("jetracer-tatami").actuators
    err = lambda r: abs(r.estimates["actuators.esc_tau_s"].value / truth.esc_tau_s - 1)  # noqa: E731
    assert err(identified) < err(plain) - 0.05, (err(plain), err(identified))
    e = identified.estimates["actuators.esc_tau_s"]
    assert "bias-corrected" in e.method and "bias-corrected" not in plain.estimates["actuators.esc_tau_s"].method
    assert e.low <= e.value <= e.high
    for k in ("actuators.steering_offset", "dynamics.max_steer_rad", "dynamics.max_speed_mps"):  # not corrected
        assert identified.estimates[k].value == plain.estimates[k].value


@pytest.mark.slow
def test_the_calibrated_twin_replays_held_out_drives_closer_than_the_stock_twin(identified):
    for horizon in ("1s", "3s"):
        f = identified.fidelity[horizon]
        assert f["segments"] >= 3
        assert f["calibrated"]["yaw_rate"] < 0.6 * f["stock"]["yaw_rate"]
        assert f["calibrated"]["speed"] < 0.6 * f["stock"]["speed"]


@pytest.mark.slow
def test_identify_writes_a_profile_the_twin_loads_with_its_report(tatami, tmp_path, capsys):
    out = tmp_path / "calibrated.json"
    assert main(["identify", str(tatami), "--out", str(out), "--camera-minutes", "0"]) == 0
    text = capsys.readouterr().out
    assert "fidelity 1s" in text and "actuators.dead_time_s" in text and "best guess actuators.servo_rate" in text
    prof = load_profile(str(out))  # the schema of 'reality show --json'
    report = json.loads(out.with_name("calibrated.report.json").read_text())
    assert prof.actuators.dead_time_s == pytest.approx(report["estimates"]["actuators.dead_time_s"]["value"])
    assert prof.camera.hfov_deg == load_profile("twin").camera.hfov_deg  # not identifiable: the twin's value
    assert "camera.hfov_deg" in report["not_identified"] and "track.surface" in report["not_identified"]
    assert set(report["best_guesses"]) == {"actuators.servo_rate"}
    assert out.with_name("calibrated.fidelity.png").stat().st_size > 20_000
    from snowlane.logs.rerun_log import rrd_entities

    rows = rrd_entities(out.with_name("calibrated.fidelity.rrd"))  # what 'snowlane review' shows
    for series in ("recorded", "stock", "calibrated"):
        assert rows[f"/window_1/yaw_rate/{series}"] > 100 and rows[f"/window_1/speed/{series}"] > 100


def test_a_recording_without_t265_says_what_is_missing(tmp_path):
    synthetic_recording(tmp_path / "s" / "session.mcap", steps=120, t265=False)
    with pytest.raises(ValueError, match="no T265 samples"):
        identify(tmp_path, IdentifyConfig(camera_minutes=0.0))
    assert main(["identify", str(tmp_path), "--out", str(tmp_path / "c.json")]) == 2


@pytest.mark.slow
def test_too_little_excitation_gives_partial_results_that_say_so(tmp_path):
    synthetic_recording(tmp_path / "s" / "session.mcap", steps=450)  # 15 s straight at constant commands
    res = identify(tmp_path, IdentifyConfig(camera_minutes=0.0))
    assert any("steering steps" in w for w in res.warnings) and any("throttle hardly varied" in w for w in res.warnings)
    assert "t265.latency_s" in res.estimates  # what the data do show is still identified
    assert "dynamics.esc_deadband" in res.not_identified
    assert res.profile.actuators.dead_time_s >= 0  # a profile comes out all the same


def test_recordings_of_another_car_are_not_mixed_in(tmp_path):
    synthetic_recording(tmp_path / "a" / "session.mcap", steps=120, car_id="car-a")
    with pytest.raises(ValueError, match=r"no drive.*another car \('car-a', not 'car-b'\)"):
        identify(tmp_path, IdentifyConfig(camera_minutes=0.0, car_id="car-b"))


def test_the_dead_time_acts_at_the_physics_step_not_the_control_period():
    """The twin's servo model runs at the physics rate: a 45-ms dead time shows 45 ms late (to the nearest
    physics step), not rounded up to two 33-ms control periods."""
    from snowlane.sim.emulated import ActuatorEmulator, ActuatorProfile

    emu = ActuatorEmulator(ActuatorProfile(dead_time_s=0.045, servo_tau_s=0.0, servo_rate=0.0, servo_backlash=0.0,
                                           steering_offset=0.0, esc_tau_s=0.0), step_s=1 / 90)
    out = [emu.apply(1.0 if k >= 0 else 0.0, 0.0, k / 90)[0] for k in range(-3, 12)]
    first = np.flatnonzero(np.array(out) > 0.5)[0] - 3
    assert first / 90 == pytest.approx(0.045, abs=0.5 / 90)


def test_a_noise_free_t265_gives_zero_noise_not_a_crash():
    from types import SimpleNamespace

    from snowlane.transfer.identify import t265_stats

    t = np.arange(4000) / 200.0
    cols = [t, t + 0.006, 0.5 * t, 0 * t, 0 * t, 0.5 + 0 * t, 0 * t, 0 * t, 3 + 0 * t]  # straight at 0.5 m/s, exact
    stats, _ = t265_stats([SimpleNamespace(t265=np.stack(cols, axis=1))])
    for k in ("position_noise_m", "yaw_noise_rad", "velocity_noise_mps", "yaw_rate_noise"):
        v, lo, hi = stats[k]
        assert v == pytest.approx(0.0, abs=1e-6) and lo <= v <= hi
    assert stats["latency_s"][0] == pytest.approx(0.006, abs=1e-6)


def test_a_fit_the_data_cannot_pin_down_keeps_the_twins_values():
    """The drive fit of a policy's own drives (little throttle variation), as measured: free speed 11.1 m/s in
    [5.4, 16.9] (true 3.2). The whole drive fit is dropped, with the reason; a precise steering fit stays."""
    from snowlane.transfer.identify import Estimate, imprecise_fits

    e = lambda f, v, lo, hi: Estimate(f, v, lo, hi, 2.4, "fit")  # noqa: E731
    est = {f.field: f for f in (
        e("dynamics.max_speed_mps", 11.13, 5.40, 16.87), e("dynamics.stall_force_n", 13.3, 12.5, 14.1),
        e("dynamics.rolling_resistance", 0.211, 0.169, 0.253), e("actuators.esc_tau_s", 0.093, 0.085, 0.10),
        e("actuators.dead_time_s", 0.0756, 0.0742, 0.0769), e("actuators.steering_offset", 0.030, 0.0296, 0.0309),
        e("dynamics.max_steer_rad", 0.402, 0.4016, 0.4026))}
    bad = imprecise_fits(est)
    assert set(bad) == {"dynamics.max_speed_mps", "dynamics.stall_force_n", "dynamics.rolling_resistance",
                        "actuators.esc_tau_s"}
    assert "drive fit is not pinned down" in bad["dynamics.rolling_resistance"] and "--excite" in bad["actuators.esc_tau_s"]
    assert "dynamics.max_speed_mps 11.13 [5.4, 16.87]" in bad["dynamics.stall_force_n"]
    est["actuators.steering_offset"] = e("actuators.steering_offset", 0.03, -0.01, 0.07)
    assert "actuators.dead_time_s" in imprecise_fits(est)  # an imprecise offset: the steering fit goes too


def test_the_drive_model_is_the_esc_and_motor_stepped_sample_by_sample():
    """The vectorised drive model (lags filtered over the whole grid, only the speed stepped) against the model's
    equations stepped one sample at a time in plain Python: lag, lag, dead band, battery sag, motor, brake, drag."""
    import math
    from types import SimpleNamespace

    from snowlane.transfer import identify as idm

    rng = np.random.default_rng(3)
    stamps = np.arange(600) / 30
    levels = rng.choice([-0.3, 0.0, 0.05, 0.2, 0.4, 0.6], size=40)
    action = np.stack([np.zeros(600), np.repeat(levels, 15)], axis=1)
    drive = SimpleNamespace(cmd_stamp=stamps, period_s=1 / 30, action=action)
    h = 1 / idm.GRID_HZ
    k = int(round(2.0 / h))
    wins = [idm._Window(drive, t0, np.zeros(1), np.zeros(1), np.full(k, v0)) for t0, v0 in ((1.0, 0.0), (7.5, 1.2))]
    tau, band, accel, vmax, drag, sag = p = np.array([0.1, 0.06, 4.0, 3.0, 0.2, 0.1])
    dead, tau0 = 0.08, 0.03
    got = idm.drive_model(wins, p, dead, (0.0, tau0))
    u = idm._delayed(wins, 1, dead)
    a, a0 = math.exp(-h / tau), math.exp(-h / tau0)
    for w, win in enumerate(wins):
        y = y0 = u[w, 0]
        v = win.speed_grid[0]
        for j in range(k):
            y = u[w, j] + (y - u[w, j]) * a
            y0 = y + (y0 - y) * a0
            thr = y0 * 0.5 * (1 + math.tanh((abs(y0) - band) / idm.DEADBAND_EDGE)) * max(1 - sag * (win.t0 + j * h) / 60, 0.2)
            dv = idm.BRAKE_MPS2 * thr if thr < 0 and v > 0.05 else accel * min(max(thr - v / vmax, -1.0), 1.0)
            v = max(v + h * (dv - (drag if v > 0.01 else 0.0)), 0.0)
            assert got[w, j] == pytest.approx(v, abs=1e-12), (w, j)
    assert got[0, -1] > 0.25 and got[1, -1] < 0.5  # one window sped up from rest, the other slowed from 1.2 m/s


def _random_windows(idm, seed: int):
    from types import SimpleNamespace

    rng = np.random.default_rng(seed)
    stamps = np.arange(600) / 30
    action = np.stack([np.repeat(rng.uniform(-1, 1, 40), 15), np.repeat(rng.choice([-0.3, 0.0, 0.1, 0.4], 40), 15)],
                      axis=1)
    drive = SimpleNamespace(cmd_stamp=stamps, period_s=1 / 30, action=action)
    k = int(round(2.0 * idm.GRID_HZ))
    return [idm._Window(drive, t0, np.array([t0 + 0.5, t0 + 1.2]), np.zeros(2), np.full(k, v0))
            for t0, v0 in ((1.0, 0.0), (7.5, 1.2), (12.0, 2.0))]


def test_a_batch_of_parameter_sets_gives_each_sets_own_model_output_bit_for_bit():
    """The fits' finite differences simulate all perturbed sets in one batch: each set's output must be the
    single-set call's, for both models, with the stock twin's response after them fixed or fitted per set."""
    from snowlane.transfer import identify as idm

    wins = _random_windows(idm, 4)
    rng = np.random.default_rng(5)
    steer = np.array([rng.uniform(lo, hi, 4) for lo, hi in zip(*idm.STEER_BOUNDS)])  # (7, 4)
    steer[3, 0] = 0.0  # no play, and a set without a lag
    steer[1, 1] = 0.0
    posts = (None, (0.01, 0.02, 6.0), (rng.uniform(0, 0.1, 4), np.array([0.0, 0.01, 0.02, 0.05]),
                                        np.array([0.0, 3.0, 6.0, 30.0])))
    for post in posts:
        batch = idm.steer_model(wins, steer, post)
        for b in range(4):
            one = post if post is None or np.ndim(post[0]) == 0 else tuple(float(x[b]) for x in post)
            assert np.array_equal(batch[b], idm.steer_model(wins, steer[:, b], one))
    drive = np.array([rng.uniform(lo, hi, 3) for lo, hi in zip(*idm.DRIVE_BOUNDS)])
    drive[0, 2] = 0.0
    for post in ((0.0, 0.03), (0.0, np.array([0.0, 0.02, 0.1]))):
        batch = idm.drive_model(wins, drive, 0.05, post)
        for b in range(3):
            one = (0.0, float(np.atleast_1d(post[1])[b % np.size(post[1])]))
            assert np.array_equal(batch[b], idm.drive_model(wins, drive[:, b], 0.05, one))


def test_the_batched_jacobian_is_scipys_forward_difference():
    """Steps, one-sided near a bound and at zero, as least_squares(jac='2-point', diff_step=1e-3) takes them."""
    from scipy.optimize._numdiff import approx_derivative

    from snowlane.transfer import identify as idm

    wins = _random_windows(idm, 6)
    fun, _ = idm._objective(wins, lambda p: idm.drive_model(wins, p, 0.05, (0.0, 0.02)))
    lo, hi = (np.array(b) for b in idm.DRIVE_BOUNDS)
    jac = fun.jacobian(idm.DRIVE_BOUNDS, 1e-3)
    for x in (np.array([0.1, 0.05, 4.0, 3.0, 0.2, 0.1]), hi - 1e-6, lo + 1e-6, np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0])):
        want = approx_derivative(fun, x, method="2-point", rel_step=1e-3, bounds=(lo, hi))
        assert np.allclose(jac(x), want, rtol=1e-9, atol=1e-12)
        fun(x)  # with the residuals at x cached, as least_squares calls them
        assert np.allclose(jac(x), want, rtol=1e-9, atol=1e-12)


def test_the_camera_latency_is_timed_whatever_the_frame_budget_leaves_of_a_drive(monkeypatch):
    """The camera's lag behind the T265 yaw, from a perceived heading that is the yaw 50 ms late; the 0.1-minute
    budget (180 frames) leaves the second drive 5 frames, which must be skipped, not filtered (it raised a numpy
    broadcast error on a real 5-minute recording of an unseen reality)."""
    from types import SimpleNamespace

    import snowlane.perception.pipeline as pipeline
    from snowlane.transfer.identify import camera_latency

    class Heading:  # the "perception": each frame is its heading already
        def __init__(self, **kw):
            pass

        def __call__(self, frame):
            return SimpleNamespace(heading_rad=frame)

    monkeypatch.setattr(pipeline, "PerceptionPipeline", Heading)
    rng = np.random.default_rng(0)

    def drive(n_frames, t0):
        t = t0 + np.arange(0, n_frames / 30 + 1, 1 / 200)
        freqs, phases = rng.uniform(0.7, 3.0, 6), rng.uniform(0, 2 * np.pi, 6)
        yaw = lambda x: 0.05 * np.sin(2 * np.pi * freqs[:, None] * x + phases[:, None]).sum(0)  # noqa: E731
        t265 = np.zeros((len(t), 8))
        t265[:, 0], t265[:, 4] = t, yaw(t)
        ts = t0 + 0.5 + np.arange(n_frames) / 30
        phi = yaw(ts - 0.05)
        return SimpleNamespace(has_frame=np.ones(n_frames, bool), frame_stamp=ts, jpeg=[b"x"] * n_frames,
                               frame=lambda i, phi=phi: float(phi[i]), t265=t265)

    drives = [drive(175, 0.0), drive(100, 100.0)]
    got, why = camera_latency(drives, [(-np.inf, np.inf)] * 2, minutes=0.1, jitter_s=0.0)
    assert why is None
    lag, lo, hi, used = got
    assert lag == pytest.approx(0.05, abs=0.005) and lo <= lag <= hi
    assert used == pytest.approx(174 / 30 / 60)  # the first drive alone
