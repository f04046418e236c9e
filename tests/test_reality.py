"""Reality profiles: the twin profile is the twin, each effect does what it says, bad files are named."""

import dataclasses
import json
import math

import numpy as np
import pytest

from snowlane.agents.classical import Stanley
from snowlane.cli import main
from snowlane.perception.labeller import ClothoidLabeller
from snowlane.sim.camera import SKY_RGB, FastRenderer
from snowlane.sim.emulated import ActuatorEmulator
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.lens import Lens, LensRenderer
from snowlane.sim.reality import (
    DEFAULT_RANGES,
    NEUTRAL_ACTUATORS,
    TATAMI,
    TWIN,
    CameraProfile,
    DynamicsProfile,
    TrackProfile,
    load_profile,
    load_ranges,
    profile_from_dict,
)
from snowlane.sim.texture import town_texture


def _run(steps=60, **kw):
    env = LaneKeepingEnv(observation="image", width=64, height=64, town="birch", **kw)
    obs, _ = env.reset(seed=5)
    out = [obs["image"].copy(), obs["kinematics"].copy()]
    for k in range(steps):
        obs, r, term, trunc, info = env.step(np.array([0.3 * math.sin(k / 7), 0.4]))
        out += [obs["image"].copy(), obs["kinematics"].copy(), r, info["x"], info["y"]]
    env.close()
    return out


def test_the_twin_profile_is_the_training_twin_bit_for_bit():
    plain, twin = _run(), _run(reality="twin")
    assert len(plain) == len(twin) and all(np.array_equal(a, b) for a, b in zip(plain, twin))
    tatami = _run(reality="jetracer-tatami")
    assert not np.array_equal(plain[-4], tatami[-4])  # and a real profile is not


def test_radial_distortion_bends_a_straight_line():
    img = np.zeros((96, 96, 3), np.uint8)
    img[:, 70] = 255  # a vertical line off the image centre
    col = lambda im: np.array([np.argmax(im[r, :, 0]) for r in range(8, 88)])  # noqa: E731
    straight = Lens(CameraProfile(), 96, 96)
    assert np.ptp(col(straight(img))) == 0
    barrel = Lens(dataclasses.replace(CameraProfile(), k1=-0.25), 96, 96)
    # the lens pushes the rendered (wider) view toward the centre, most at the image's top and bottom
    bent = col(barrel(img))
    assert np.ptp(bent) >= 3 and bent[len(bent) // 2] > max(bent[0], bent[-1])


@pytest.mark.parametrize("name", ["jetracer-tatami", "random:3", "random:8"])
def test_the_lens_renderer_draws_the_pinhole_render_seen_through_the_lens(name):
    """The one-pass renderer the env uses under a profile with a lens agrees with rendering a pinhole frame
    and remapping it through :meth:`Lens.geometry`: the same road in the same place, the same horizon."""
    tex, frame = town_texture("maple")
    lens = Lens(load_profile(name).camera, 96, 96)
    sky = np.array(SKY_RGB, np.uint8)
    two_step = lens.geometry(FastRenderer(lens.render_camera, tex, frame).render(4.0, 0.0, 0.1))
    fused = LensRenderer(lens, tex, frame).render(4.0, 0.0, 0.1)
    diff = np.abs(two_step.astype(int) - fused.astype(int))
    assert np.median(diff) == 0 and diff.mean() < 5  # one interpolation instead of two: only edges differ
    horizon = lambda im: np.argmin(np.all(im == sky, axis=2), axis=0)  # noqa: E731  first road row per column
    assert np.abs(horizon(two_step) - horizon(fused)).max() <= 2
    shifted = LensRenderer(lens, tex, frame).render(4.0, 0.05, 0.1)  # 5 cm to the left: the road moves
    assert np.abs(shifted.astype(int) - fused.astype(int)).mean() > 2 * diff.mean()


def test_an_env_under_a_lens_profile_renders_in_one_pass_and_the_twin_does_not():
    for reality, one_pass in (("jetracer-tatami", True), ("twin", False)):
        env = LaneKeepingEnv(observation="state", town="maple", width=64, height=64, reality=reality)
        env.reset(seed=0)
        img = env.camera_image()
        assert isinstance(env.renderer(), LensRenderer) == one_pass and img.shape == (64, 64, 3)
        env.close()


def test_a_dead_time_delays_a_command_by_that_time():
    dead = dataclasses.replace(NEUTRAL_ACTUATORS, dead_time_s=0.1)
    em = ActuatorEmulator(dead)
    dt = 1 / 30
    out = [em.apply(0.0 if k < 3 else 0.5, 0.2, k * dt)[0] for k in range(12)]
    first = next(k for k, v in enumerate(out) if v != 0.0)
    assert first == 3 + 3 and out[first] == 0.5  # 0.1 s = 3 control steps after the step at k = 3
    profile = dataclasses.replace(TWIN, actuators=dead)
    steer = {}
    for name, reality in (("twin", "twin"), ("dead", profile)):
        env = LaneKeepingEnv(observation="state", town="maple", reality=reality, start_noise=False)
        env.reset(seed=1)
        steer[name] = [env.step(np.array([0.0 if k < 3 else 1.0, 0.3]))[4] and env.world.car._steer_target
                       for k in range(10)]
        env.close()
    moved = lambda s: next(k for k, v in enumerate(s) if v != 0.0)  # noqa: E731
    assert moved(steer["dead"]) - moved(steer["twin"]) == 3


def test_a_mount_pitch_offset_moves_the_horizon_by_the_expected_rows():
    tex, frame = town_texture("maple")
    rows = {}
    for pitch in (22.0, 27.0):
        lens = Lens(dataclasses.replace(CameraProfile(), pitch_deg=pitch), 96, 96)
        img = FastRenderer(lens.render_camera, tex, frame).render(4.0, 0.0, 0.0)
        sky = np.all(img == np.array(SKY_RGB, np.uint8), axis=2).all(axis=1)
        rows[pitch] = int(np.argmin(sky))  # first row that shows ground
    cam = Lens(CameraProfile(), 96, 96).render_camera
    # the farthest ground drawn (far_m ahead) sits at atan(h / far) below the axis: rows = f (tan(p2 - a) - tan(p1 - a))
    a = math.atan(cam.mount_height_m / cam.far_m)
    expected = cam.fx * (math.tan(math.radians(27.0) - a) - math.tan(math.radians(22.0) - a))
    assert abs((rows[22.0] - rows[27.0]) - expected) <= 1.0


def test_the_labeller_finds_the_tape_on_clean_tatami_frames():
    tatami_track = dataclasses.replace(TWIN, name="tatami-track", track=dataclasses.replace(
        TATAMI.track, glare_spots=0, occluders=0, missing_segments=0, oil_patches=0))
    env = LaneKeepingEnv(width=224, height=224, snow="none", hidden_markers=0, town="maple", low_friction_patches=0,
                         reality=tatami_track)
    obs, _ = env.reset(seed=7)
    lab = ClothoidLabeller(env.cam)
    ok, errors = 0, []
    for t in range(200):
        obs, _, term, trunc, _ = env.step(Stanley()(obs))
        if term or trunc:
            break
        if t % 10 == 0:
            st = env.state
            gt = env.route.centerline_coefficients(st.x, st.y, st.yaw, env.proj.index, 1.1)
            res = lab.label(env.camera_image(snowy=False))
            if res.ok:
                ok += 1
                errors.append(abs(res.coefficients[0] - gt[0]))
    env.close()
    # half the frames or more labelled; c0 within 2.5 cm (the labeller was tuned on 2.5 cm paint: on 4 cm tape its
    # median error is ~1.7 cm against ~0.7 cm on the same mats with 2.5 cm tape, measured)
    assert ok >= 10 and np.median(errors) < 0.025


def test_dynamics_effects_each_change_what_they_should():
    def drive(d: DynamicsProfile, steering: float, throttle: float, steps: int = 90):
        env = LaneKeepingEnv(observation="state", town="maple", low_friction_patches=0, start_noise=False,
                             reality=dataclasses.replace(TWIN, dynamics=d))
        env.reset(seed=2)
        for _ in range(steps):
            env.step(np.array([steering, throttle]))
        st = env.state
        env.close()
        return st
    base = DynamicsProfile()
    assert drive(dataclasses.replace(base, esc_deadband=0.2), 0.0, 0.15).vx < 0.01 < drive(base, 0.0, 0.15).vx
    heavy = drive(dataclasses.replace(base, mass_kg=5.0, rolling_resistance=0.05), 0.0, 0.4)
    assert heavy.vx < drive(base, 0.0, 0.4).vx
    left = drive(dataclasses.replace(base, steer_asymmetry=0.3), -1.0, 0.3, 30)
    right = drive(dataclasses.replace(base, steer_asymmetry=0.3), 1.0, 0.3, 30)
    assert abs(left.steer_rad) > abs(right.steer_rad) * 1.25  # the left lock is larger


def test_track_mu_and_oil_patches_reach_the_physics():
    tr = dataclasses.replace(TrackProfile(), surface="tatami", mu=0.4, oil_patches=2, oil_mu=0.15)
    env = LaneKeepingEnv(observation="state", town="alder", reality=dataclasses.replace(TWIN, track=tr))
    env.reset(seed=4)
    assert env.world.mu == 0.4 and len(env.oil) == 2 and all(q.mu == 0.15 for q in env.oil)
    assert {f["kind"] for f in (env.road_texture() is not None and env.features)} >= {"oil"}
    env.close()


def test_random_profiles_are_reproducible_and_inside_their_ranges():
    a, b = load_profile("random:11"), load_profile("random:11")
    assert a == b and a != load_profile("random:12")
    for key, (lo, hi) in DEFAULT_RANGES.items():
        part, name = key.split(".")
        assert lo - 0.5 <= getattr(getattr(a, part), name) <= hi + 0.5, key
    assert profile_from_dict(json.loads(a.to_json()), "x.json") == a  # the JSON round trip is exact


@pytest.mark.parametrize("edit, field", [
    ({"camera": {"k3": 0.1}}, "camera.k3"),
    ({"colour": "red"}, "colour"),
    ({"dynamics": {"mass_kg": -1}}, "dynamics.mass_kg"),
    ({"camera": {"hfov_deg": "wide"}}, "camera.hfov_deg"),
    ({"camera": {"noise": True}}, "camera.noise"),
    ({"track": {"surface": "ice"}}, "track.surface"),
    ({"dynamics": {"wheel_mu": [1, 1]}}, "dynamics.wheel_mu"),
    ({"camera": {"k1": -0.6, "k2": 0.0}}, "camera.k1"),
    ({"t265": {"latency_s": 5}}, "t265.latency_s"),
    ({"actuators": {"dead_time_s": -0.1}}, "dead_time_s"),
])
def test_bad_profile_files_name_the_field(edit, field, tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**json.loads(TATAMI.to_json()), **{k: {**json.loads(TATAMI.to_json()).get(k, {}), **v}
                                                                      if isinstance(v, dict) else v
                                                                      for k, v in edit.items()}}))
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        load_profile(str(path))
    assert main(["reality", "show", str(path)]) == 2
    assert field in capsys.readouterr().err


def test_unreadable_profiles_and_ranges_are_clear_errors(tmp_path):
    (tmp_path / "bin.json").write_bytes(bytes(range(256)))
    for spec, match in ((str(tmp_path), "is a folder"), ("atlantis", "not a profile name"),
                        (str(tmp_path / "bin.json"), "not a JSON profile"), ("random:x", "random:<integer seed>")):
        with pytest.raises(ValueError, match=match):
            load_profile(spec)
    (tmp_path / "r.json").write_text(json.dumps({"camera.zoom": [0, 1]}))
    with pytest.raises(ValueError, match="camera.zoom"):
        load_ranges(str(tmp_path / "r.json"))
    with pytest.raises(ValueError, match="randomize"):
        LaneKeepingEnv(reality="twin", randomize="default")


def test_randomized_training_env_draws_a_profile_per_episode():
    env = LaneKeepingEnv(observation="state", town="maple", randomize="default")
    env.reset(seed=1)
    first = env.profile
    env.reset(seed=2)
    assert first != env.profile and env.profile.track.surface == "tatami"
    env.reset(seed=1)
    assert env.profile == first
    env.close()


def test_ranges_around_a_reality_draw_only_the_ranged_fields(tmp_path):
    """What 'snowlane fine-tune' does with an identified profile: narrow ranges around it, the rest kept."""
    from snowlane.transfer.finetune import narrow_ranges

    base = load_profile("jetracer-tatami")
    ranges = narrow_ranges(base, 1.0)
    assert ranges["actuators.dead_time_s"][0] < base.actuators.dead_time_s < ranges["actuators.dead_time_s"][1]
    (tmp_path / "narrow.json").write_text(json.dumps(ranges))
    env = LaneKeepingEnv(observation="state", town="maple", reality="jetracer-tatami", randomize=str(tmp_path / "narrow.json"))
    env.reset(seed=1)
    p = env.profile
    lo, hi = ranges["actuators.dead_time_s"]
    assert lo <= p.actuators.dead_time_s <= hi and p.actuators.dead_time_s != base.actuators.dead_time_s
    assert p.camera == base.camera and p.track == base.track  # not ranged: the reality's own
    env.close()


def test_reality_cli_show_json_round_trips_and_frame_writes_a_png(tmp_path, capsys):
    assert main(["reality", "show", "random:3", "--json"]) == 0
    (tmp_path / "p.json").write_text(capsys.readouterr().out)
    assert load_profile(str(tmp_path / "p.json")) == load_profile("random:3")
    assert main(["reality", "show", "jetracer-tatami"]) == 0
    assert "jetcam CSICamera defaults" in capsys.readouterr().out
    assert main(["reality", "frame", "jetracer-tatami", "--out", str(tmp_path / "f.png"), "--size", "96"]) == 0
    import cv2
    img = cv2.imread(str(tmp_path / "f.png"))
    assert img is not None and img.shape[1] == 2 * 96 + 8
    left, right = img[30:, :96].astype(int), img[30:, 104:].astype(int)
    assert np.abs(left - right).mean() > 20  # the profile's camera and track look different


def test_the_fused_actuator_emulator_equals_its_composed_models_bit_for_bit():
    """ActuatorEmulator.apply inlines DeadTime, RateLimit, FirstOrderLag, Backlash, Offset and the chains' clips (the
    twin calls it at the physics rate); the composed models are the reference, over random commands, irregular
    steps and profiles with each part off in turn."""
    import dataclasses

    from snowlane.sim.emulated import ActuatorProfile

    rng = np.random.default_rng(3)
    base = ActuatorProfile(steering_offset=0.04, servo_backlash=0.05)
    for profile in (base, dataclasses.replace(base, servo_rate=0.0), dataclasses.replace(base, servo_tau_s=0.0),
                    dataclasses.replace(base, esc_tau_s=0.0, dead_time_s=0.0),
                    dataclasses.replace(base, dead_time_s=0.031, servo_backlash=0.0, steering_offset=-0.9)):
        em = ActuatorEmulator(profile, 1 / 90)
        dead, servo, esc = em.reference_chain(1 / 90)
        t, got, ref = 0.0, [], []
        cmd = (0.0, 0.0)
        for k in range(600):
            if k % 3 == 0:  # a new command each control period, sometimes the same again
                cmd = cmd if rng.random() < 0.2 else tuple(float(v) for v in rng.uniform(-1, 1, 2))
            got.append(em.apply(*cmd, t))
            s, th = dead(cmd, t)
            ref.append((servo(s, t), esc(th, t)))
            t += 1 / 90 if rng.random() < 0.9 else float(rng.uniform(0.001, 0.05))
        assert got == ref, profile
        assert len({g[0] for g in got}) > 100  # the servo moved
