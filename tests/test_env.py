import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import snowlane  # noqa: F401  (registers the env)
from snowlane.agents.classical import PurePursuit, Stanley
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.task import RewardConfig

ENV_ID = "snowlane/LaneKeeping-v0"


@pytest.mark.parametrize("observation", ["state", "image"])
def test_check_env_passes_for_every_mode(observation):
    env = gym.make(ENV_ID, observation=observation, render_mode="rgb_array")
    check_env(env.unwrapped)
    env.close()


def test_make_keywords_reach_the_config():
    env = gym.make(ENV_ID, observation="image", town="cedar", friction=0.5, snow="light", width=64, height=48)
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (48, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["kinematics"].shape == (3,)
    assert info["town"] == "cedar" and info["friction"] in (0.5, env.unwrapped.config.patch_friction)
    env.close()


def _rollout(env, seed, steps=60):
    obs, info = env.reset(seed=seed)
    out = [obs.copy()]
    ctrl = Stanley()
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(ctrl(obs))
        out.append(np.concatenate([obs, [r, info["x"], info["y"]]]))
        if term or trunc:
            break
    return np.concatenate(out)


def test_same_seed_same_episode_bit_for_bit():
    env = LaneKeepingEnv(town="all")
    first = _rollout(env, 42)
    _rollout(env, 7)  # another episode in between leaves nothing behind
    again = _rollout(env, 42)
    fresh = _rollout(LaneKeepingEnv(town="all"), 42)
    assert np.array_equal(first, again) and np.array_equal(first, fresh)
    assert not np.array_equal(first[:7], _rollout(env, 43)[:7])


def test_same_seed_same_camera_frames():
    a, b = LaneKeepingEnv(observation="image"), LaneKeepingEnv(observation="image")
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    for _ in range(10):
        oa, *_ = a.step(np.array([0.1, 0.3]))
        ob, *_ = b.step(np.array([0.1, 0.3]))
    assert np.array_equal(oa["image"], ob["image"])


def test_reward_terms_are_in_info_and_sum_to_the_reward():
    env = LaneKeepingEnv()
    env.reset(seed=1)
    env.step(np.array([0.0, 0.4]))
    _, r, _, _, info = env.step(np.array([0.5, 0.2]))
    terms = {k: v for k, v in info.items() if k.startswith("reward_")}
    assert set(terms) == {f"reward_{n}" for n in
                          ("progress", "lateral", "heading", "smoothness", "throttle", "edge", "slip", "standstill",
                           "failure")}
    assert r == pytest.approx(sum(terms.values()))
    cfg = RewardConfig()
    assert info["reward_smoothness"] == pytest.approx(-cfg.smoothness * (0.5 ** 2 + 0.2 ** 2), rel=1e-6)
    assert info["reward_throttle"] == pytest.approx(-cfg.throttle * 0.2 ** 2, rel=1e-6)
    assert info["reward_progress"] > 0
    half = info["lane_width_m"] / 2
    assert info["reward_lateral"] == pytest.approx(-cfg.w_lateral * (info["lateral_error_m"] / half) ** 2)
    for key in ("lateral_error_m", "heading_error_rad", "speed_mps", "lane_width_m", "friction"):
        assert math.isfinite(info[key])


def test_lane_departure_terminates_with_a_penalty_and_reset_gives_a_valid_start():
    env = LaneKeepingEnv(low_friction_patches=0)
    env.reset(seed=3)
    for _t in range(300):
        _, r, term, trunc, info = env.step(np.array([1.0, 0.5]))  # full right lock
        if term or trunc:
            break
    assert term and not trunc and info["event"] == "departure"
    assert abs(info["lateral_error_m"]) > info["lane_width_m"] / 2
    assert info["reward_failure"] == -RewardConfig().w_failure
    obs, info = env.reset(seed=4)
    assert abs(info["lateral_error_m"]) < 0.05 and abs(info["heading_error_rad"]) < 0.06


def test_time_limit_truncates():
    env = LaneKeepingEnv(max_episode_s=0.5)
    obs, _ = env.reset(seed=2)
    ctrl = Stanley()
    for t in range(100):  # noqa: B007 - t counts the steps taken
        obs, _, term, trunc, info = env.step(ctrl(obs))
        if term or trunc:
            break
    assert trunc and not term and t + 1 == 15


@pytest.mark.parametrize("controller", [Stanley(), PurePursuit()], ids=["stanley", "pure-pursuit"])
def test_classical_controllers_keep_the_lane_to_the_goal(controller):
    env = LaneKeepingEnv(town="maple", friction=0.6, low_friction_patches=0, max_episode_s=120)
    obs, info = env.reset(seed=100)
    errors = []
    while True:
        obs, _, term, trunc, info = env.step(controller(obs))
        errors.append(info["lateral_error_m"])
        if term or trunc:
            break
    assert info["event"] == "goal"
    assert math.sqrt(np.mean(np.square(errors))) < 0.05


def test_out_of_range_actions_are_clipped():
    env = LaneKeepingEnv()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5.0, -7.0]))
    assert info["steering"] == 1.0 and info["throttle"] == -1.0


@pytest.mark.parametrize("kwargs, match", [
    ({"town": "atlantis"}, "unknown town 'atlantis'"),
    ({"friction": -0.5}, "friction must be a positive number"),
    ({"friction": float("nan")}, "friction"),
    ({"width": 0}, "width and height must be positive"),
    ({"snow": "slush"}, "snow must be one of"),
    ({"observation": "lidar"}, "observation must be one of"),
    ({"renderer": "vulkan"}, "renderer"),
])
def test_bad_config_names_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LaneKeepingEnv(**kwargs)


def test_unknown_keyword_is_rejected():
    with pytest.raises(TypeError, match="unknown LaneKeeping option"):
        LaneKeepingEnv(frction=0.5)


@pytest.mark.parametrize("action, match", [
    ([float("nan"), 0.0], "finite"), ([0.0, float("inf")], "finite"), ([0.0], "2 values")])
def test_bad_actions_are_rejected(action, match):
    env = LaneKeepingEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(np.array(action))


def test_rgb_render_is_a_picture():
    env = LaneKeepingEnv(render_mode="rgb_array", observation="image")
    env.reset(seed=0)
    env.step(np.array([0.0, 0.3]))
    img = env.render()
    assert img.shape == (320, 640, 3) and img.dtype == np.uint8
    assert img.std() > 20  # not blank
    # the car is drawn in red in the chase half
    red = (img[:, :320, 0] > 200) & (img[:, :320, 1] < 80) & (img[:, :320, 2] < 80)
    assert red.sum() > 20


def test_standing_still_ends_the_episode_as_a_stall():
    env = LaneKeepingEnv(low_friction_patches=0)
    env.reset(seed=5)
    for t in range(400):  # noqa: B007 - t counts the steps taken
        _, r, term, trunc, info = env.step(np.array([0.0, 0.0]))
        if term or trunc:
            break
    assert term and info["event"] == "stall" and t + 1 == 120  # 2 s grace, then 2 s stalled
    assert info["reward_failure"] == -RewardConfig().w_failure
    assert info["reward_standstill"] == -RewardConfig().w_standstill


def test_progress_reward_peaks_at_the_reference_speed():
    from snowlane.sim.task import _progress

    assert _progress(0.5, 1.0) == 0.5 and _progress(1.0, 1.0) == 1.0
    assert _progress(3.0, 1.0) == -1.0  # racing at 3 v_ref costs more than standing still earns
