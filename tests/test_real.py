import json
import math

import numpy as np
import pytest

from snowlane.real.calibration import Calibration, CommandLimiter
from snowlane.real.devices import Frame, T265Pose
from snowlane.real.estimator import SpeedPoseEstimator
from snowlane.real.stack import CarStack, WatchdogConfig
from snowlane.sim.emulated import (
    ActuatorEmulator,
    ActuatorProfile,
    Backlash,
    CameraJitter,
    Chain,
    DeadTime,
    FirstOrderLag,
    Offset,
    RateLimit,
    T265Emulator,
    T265Profile,
)

DT = 1 / 30


def run(model, inputs):
    return [model(u, k * DT) for k, u in enumerate(inputs)]


def test_dead_time_delays_by_whole_periods():
    out = run(DeadTime(0.1), [0, 1, 1, 1, 1, 1, 1])
    assert out == [0, 0, 0, 0, 1, 1, 1]  # 0.1 s = 3 periods of 1/30 s


def test_first_order_lag_reaches_63_percent_after_tau():
    lag = FirstOrderLag(0.3)
    out = run(lag, [1.0] * 10)
    assert out[9] == pytest.approx(1 - math.exp(-0.3 / 0.3), rel=1e-9)


def test_rate_limit_and_backlash_and_offset():
    assert run(RateLimit(3.0), [1, 1, 1, 1])[-1] == pytest.approx(3 * 3 * DT)
    b = Backlash(0.2)
    assert [b(u, 0) for u in (0.05, 0.3, 0.25, 0.1, -0.2)] == pytest.approx([0, 0.2, 0.2, 0.2, -0.1])
    assert Chain(Offset(0.5), lo=-1, hi=1)(0.8, 0) == 1.0


def test_actuators_execute_calibrated_commands():
    p = ActuatorProfile(dead_time_s=0.0, servo_tau_s=0.0, servo_rate=100.0, servo_backlash=0.0, steering_offset=0.0,
                        esc_tau_s=0.0)
    emu = ActuatorEmulator(p)
    cal = Calibration()
    emu(cal.servo(0.5), cal.esc(0.3), 0.0)  # the servo starts centred and slews
    steer, th = emu(cal.servo(0.5), cal.esc(0.3), 0.1)
    assert steer == pytest.approx(0.5) and th == pytest.approx(0.3)
    # a mis-trimmed servo is cancelled by the calibration file's steering_offset
    emu = ActuatorEmulator(ActuatorProfile(dead_time_s=0.0, servo_tau_s=0.0, servo_rate=100.0, servo_backlash=0.0,
                                           steering_offset=0.05, esc_tau_s=0.0))
    trimmed = Calibration(steering_offset=0.05 * 0.65)
    emu(trimmed.servo(0.0), trimmed.esc(0.0), 0.0)
    assert emu(trimmed.servo(0.0), trimmed.esc(0.0), 0.1)[0] == pytest.approx(0.0, abs=1e-9)


def test_default_actuators_lag_the_command_by_the_dead_time():
    emu = ActuatorEmulator(ActuatorProfile())
    cal = Calibration()
    steer = [emu(cal.servo(1.0), cal.esc(0.0), k * DT)[0] for k in range(12)]
    offset = ActuatorProfile().steering_offset
    assert all(s == pytest.approx(offset) for s in steer[:3]) and steer[-1] > 0.5


def test_t265_drift_noise_drops_and_gaps():
    ends = []
    for seed in range(30):
        emu = T265Emulator(T265Profile(position_noise_m=0.0, confidence_drop_rate_hz=0.0, gap_rate_hz=0.0), seed)
        for k in range(2501):  # 25 m at 1 m/s, 100 Hz
            p = emu(k * 0.01, k * 0.01, 0.0, 0.0, 1.0, 0.0, 0.0)
        ends.append([p.x - 25.0, p.y])
    sigma = float(np.std(np.array(ends)))
    assert 0.15 < sigma < 0.4  # ~1 % of 25 m
    emu = T265Emulator(T265Profile(confidence_drop_rate_hz=2.0, gap_rate_hz=2.0), seed=1)
    samples = [emu(k / 200, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for k in range(2000)]
    assert any(s is None for s in samples) and any(s is not None and s.confidence < 3 for s in samples)
    again = T265Emulator(T265Profile(confidence_drop_rate_hz=2.0, gap_rate_hz=2.0), seed=1)
    assert [again(k / 200, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for k in range(2000)] == samples  # seeded
    emu = T265Emulator(T265Profile(accel_noise=0.0, gap_rate_hz=0.0, confidence_drop_rate_hz=0.0), seed=2)
    accel = [emu(k / 200, 0.0, 0.0, 0.0, 0.5 * k / 200, 0.0, 0.0).ax for k in range(10)]
    assert accel[1:] == pytest.approx([0.5] * 9)  # d(vx)/dt of a 0.5 m/s^2 ramp
    j = CameraJitter(0.002, seed=3)
    assert all(0 <= j() < 0.02 for _ in range(100))


def test_calibration_file_errors_are_named(tmp_path):
    p = tmp_path / "cal.json"
    Calibration(steering_offset=0.1).save(p)
    assert Calibration.load(p).steering_offset == 0.1
    p.write_text(json.dumps({"steering_gian": -0.6}))
    with pytest.raises(ValueError, match="unknown field.*steering_gian"):
        Calibration.load(p)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        Calibration.load(p)
    p.write_text(json.dumps({"throttle_gain": 3.0}))
    with pytest.raises(ValueError, match="throttle_gain"):
        Calibration.load(p)
    with pytest.raises(ValueError, match="does not exist"):
        Calibration.load(tmp_path / "none.json")


def test_limiter_clips_rate_limits_and_blocks_nan():
    lim = CommandLimiter(Calibration(max_throttle=0.5, steering_rate=3.0, throttle_rate=3.0))
    assert lim(2.0, 2.0, 0.0) == (1.0, 0.5)
    s, th = lim(-1.0, 0.0, 0.1)
    assert s == pytest.approx(0.7) and th == pytest.approx(0.2)
    assert lim(float("nan"), 0.3, 0.2) == pytest.approx((0.4, 0.0))  # NaN -> (0, 0), rate-limited


def test_estimator_tracks_speed_through_noise():
    kf = SpeedPoseEstimator()
    rng = np.random.default_rng(0)
    kf.set_throttle(0.3)
    for k in range(400):
        t = k * 0.005
        v = 1.0
        kf.update(T265Pose(t, v * t + rng.normal(0, 0.003), rng.normal(0, 0.003), rng.normal(0, 0.004),
                           v + rng.normal(0, 0.05), rng.normal(0, 0.05), 0.0, 3))
    assert kf.speed == pytest.approx(1.0, abs=0.03) and kf.updates > 300
    kf.update(T265Pose(2.1, 2.1, 0, 0, 1.0, 0, 0, 0))  # confidence 0: skipped
    assert kf.skipped == 1


def test_estimator_work_is_bounded_whatever_the_stamp():
    """A stamp an hour ahead (a corrupted message, a device glitch) cost one 10 ms prediction step per 10 ms up to
    it, with the car's lock held: the car stopped answering. The filter looks at most MAX_GAP_S ahead and starts
    afresh from a sample after a longer gap."""
    from snowlane.real.estimator import MAX_GAP_S, MAX_STEP_S

    kf = SpeedPoseEstimator()
    kf.set_throttle(1.0 / kf.k)
    for k in range(100):
        kf.update(T265Pose(k * 0.005, k * 0.005, 0.0, 0.0, 1.0, 0.0, 0.0, 3))
    steps, step = [], kf._step
    kf._step = lambda t, dt: (steps.append(t), step(t, dt))
    (x, _, _), _ = kf.at(3600.0)
    assert x == pytest.approx(0.495 + MAX_GAP_S, abs=0.05) and kf.t == pytest.approx(0.495)
    kf.update(T265Pose(3600.0, 7.0, 1.0, 0.5, 1.0, 0.0, 0.0, 3))
    assert len(steps) <= MAX_GAP_S / MAX_STEP_S + 1  # 360 000 steps before
    assert kf.restarts == 1 and kf.t == 3600.0 and kf.pose == pytest.approx((7.0, 1.0, 0.5))


def test_estimator_wraps_the_yaw_residual_across_pi():
    kf = SpeedPoseEstimator()
    for k in range(50):  # heading west, the measured yaw alternating between +pi and -pi
        yaw = math.pi - 0.01 if k % 2 else -math.pi + 0.01
        kf.update(T265Pose(k * 0.005, 0.0, 0.0, yaw, -1.0, 0.0, 0.0, 3))
    assert abs(abs(kf.pose[2]) - math.pi) < 0.02  # not pulled towards 0 by a 2 pi residual
    assert kf.speed == pytest.approx(1.0, abs=0.05)  # forward speed, heading west at 1 m/s


def test_estimator_fuses_a_sample_that_arrives_after_the_frame_at_its_own_time():
    """The T265's latency: a frame stamped after samples still on their way. The look at the frame's time changes
    nothing, the samples are fused when they come, and the pose at each frame is where the car was then (the filter
    used to be moved to the frame's time, and a quarter of tatami's samples were then folded in 4-9 ms late)."""
    kf = SpeedPoseEstimator()
    kf.set_throttle(1.0 / kf.k)
    worst = 0.0
    for k in range(600):  # 1 m/s along x, 200 Hz, each frame stamped 8 ms after the newest sample in hand
        t = k * 0.005
        kf.update(T265Pose(t, t, 0.0, 0.0, 1.0, 0.0, 0.0, 3))
        if k % 7 == 3 and k > 100:
            (x, y, _), v = kf.at(t + 0.008)
            worst = max(worst, abs(x - (t + 0.008)), abs(v - 1.0))
    assert kf.updates == 599 and kf.late == 0 and kf.t == pytest.approx(2.995)
    assert worst < 1e-3
    kf.update(T265Pose(2.0, 2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 3))  # out of order: older than the last sample fused
    assert kf.late == 1 and kf.updates == 599 and kf.pose[0] == pytest.approx(2.995, abs=1e-3)


def test_estimator_turns_with_the_steering_it_sent_through_a_t265_gap():
    """An S-bend driven through a 0.25 s T265 gap: the yaw follows the commands (delayed and lagged as the
    servo does), not the yaw rate of the last sample, and a car whose lock differs from the nominal model's
    by 15 % is still followed far better than by holding that rate."""
    def drive(lock_rad, told=True):
        kf = SpeedPoseEstimator()
        kf.set_throttle(1.0 / kf.k)  # the throttle that holds 1 m/s in the filter's speed model
        dt, v, yaw, wheel = 0.005, 1.0, 0.0, 0.0
        sent = []  # (stamp, steering) as the stack sends them, one a frame
        gap = (1.0, 1.25)
        errors = []
        for k in range(int(1.4 / dt)):
            t = k * dt
            if k % 7 == 0:  # ~30 Hz frames: steer left, then right from 0.9 s (the second corner)
                steering = -0.6 if t < 0.9 else 0.6
                kf.at(t)  # the stack's look at the frame's time: nothing changes
                if told:
                    kf.set_steering(steering, t)
                sent.append((t, steering))
            due = [s for stamp, s in sent if stamp <= t - 0.08]  # the car: 80 ms dead time, 50 ms servo lag
            cmd = due[-1] if due else 0.0
            wheel = cmd + (wheel - cmd) * math.exp(-dt / 0.05)
            rate = -v * math.tan(lock_rad * wheel) / 0.26
            yaw += rate * dt
            if not gap[0] <= t < gap[1]:
                kf.update(T265Pose(t, v * t, 0.0, yaw, v * math.cos(yaw), v * math.sin(yaw), rate, 3))
            else:
                errors.append(abs(kf.at(t)[0][2] - yaw))
        return max(errors)

    nominal, mismatched, untold = drive(0.44), drive(0.44 * 1.15), drive(0.44, told=False)
    assert nominal < 0.01  # the nominal car (measured 0.004 rad)
    assert mismatched < 0.1  # 15 % more lock than the model (0.058: the change of rate is 2.1 rad/s)
    assert untold > 0.25  # not told the commands, the last sample's yaw rate is held through the gap (0.34)


class Recorder:
    observation = "state"

    def __init__(self):
        self.seen = []

    def __call__(self, obs):
        self.seen.append(obs)
        return np.array([0.2, 0.4])


class FakePipeline:
    input_hw = (32, 32)

    def __call__(self, image):
        from snowlane.perception.pipeline import Perceived

        return Perceived(np.array([-0.05, 0.0, 0.0, 0.0]), 0.05, 0.0, None)


def test_stack_feeds_its_own_perception_and_stops_on_stale_frames():
    pol = Recorder()
    stack = CarStack(pol, pipeline=FakePipeline(), watchdog=WatchdogConfig(frame_timeout_s=0.2, odom_timeout_s=0.2))
    img = np.zeros((32, 32, 3), np.uint8)
    pose = T265Pose(0.0, 0.0, 0.0, 0.0, 0.8, 0.0, 0.0, 3)
    cmd = stack.step(Frame(img, 0.0, 0), [pose], now=0.0)
    assert pol.seen[0][:3] == pytest.approx([0.05, 0.0, 0.8], abs=1e-6)  # d, phi from perception; v from the filter
    assert cmd.frame_seq == 0 and cmd.throttle > 0
    assert stack.step(Frame(img, 0.0, 0), [], now=0.01) is None  # the same frame is not handled twice
    assert stack.watchdog.check(0.1, frame_stamp_s=0.3) == "odometry"  # newest T265 sample 0.3 s old
    assert stack.watchdog.check(0.12) == "odometry"  # a check between frames keeps it (one trip, not two)
    assert stack.watchdog.check(0.5) == "frames"
    stop = stack.stop(0.5)
    assert stop.steering == 0 and stop.throttle == -1.0 and stop.frame_seq == -1  # brake: the filter says moving
    assert [w["reason"] for w in stack.watchdog.trips] == ["odometry", "frames"]
    with pytest.raises(ValueError, match="perception"):
        CarStack(pol, pipeline=None)


def test_the_curve_speed_limit_cuts_the_throttle_before_a_sharp_curve_only():
    """A 1 m-radius curve 0.5 m ahead takes 1 m/s^2 at 1 m/s: at 1.5 m/s the car brakes, at 0.8 m/s the policy's
    throttle passes; on a straight (or with the limit off) it always passes."""
    import math

    from snowlane.real.trackmap import MapAidedInputs, TrackMap

    s = np.linspace(0.0, 2.0, 800)
    arc = np.linspace(0.0, math.pi / 2, 800)[1:]
    bend = TrackMap(np.r_[np.c_[s, 0 * s], np.c_[2.0 + np.sin(arc), 1 - np.cos(arc)]], np.zeros(1599, bool))
    line = TrackMap(np.c_[np.linspace(0, 6, 1000), np.zeros(1000)], np.zeros(1000, bool))
    img = np.zeros((32, 32, 3), np.uint8)

    class Told(Recorder):  # a policy with an action history is told what was sent
        def sent(self, action):
            self.told = tuple(action)

    def throttle(track, speed, limit=1.0):
        aid = MapAidedInputs()
        aid.set_map(track)
        stack = CarStack(pol := Told(), pipeline=FakePipeline(), map_aid=aid, curve_lat_accel=limit)
        poses = [T265Pose(k / 200, 1.5 + speed * k / 200, 0.0, 0.0, speed, 0.0, 0.0, 3) for k in range(40)]
        stack.odometry(poses, 0.0)
        cmd = stack.step(Frame(img, 0.2, 0), [], now=0.2)
        assert pol.told == (cmd.steering, cmd.throttle)  # the command as sent, limits applied
        return cmd.throttle, stack.stats.speed_limited

    assert MapAidedInputs().speed_limit(1.0) == math.inf  # no map
    assert throttle(bend, 1.5) == (-0.3, 1)  # 0.5 m/s too fast: brake
    assert throttle(bend, 1.1) == (0.0, 1)  # a little too fast: coast
    assert throttle(bend, 0.8) == (pytest.approx(0.4), 0)  # the policy's own throttle
    assert throttle(line, 1.5)[1] == 0 and throttle(bend, 1.5, limit=0.0)[1] == 0
