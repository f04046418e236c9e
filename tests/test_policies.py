"""The shipped policies load without code execution and keep the lane on a held-out route."""

import numpy as np
import pytest

from snowlane.agents.config import ALGORITHMS
from snowlane.agents.registry import load_agent, load_policy, shipped_names, shipped_policy_path
from snowlane.eval.rollout import run_episode
from snowlane.seeds import EVALUATION_SEED_BASE
from snowlane.sim.env import LaneKeepingEnv


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_shipped_policy_is_small_and_drives_a_held_out_route(algo):
    path = shipped_policy_path(algo)
    assert path.exists() and path.stat().st_size < 5e6
    policy = load_policy(algo)
    assert policy.name == algo
    env = LaneKeepingEnv(observation=policy.observation, width=policy.image_size, height=policy.image_size,
                         town="maple", friction=0.6, snow="heavy", max_episode_s=20.0)
    log = run_episode(env, policy, seed=EVALUATION_SEED_BASE + 1000)
    assert log.event in ("goal", "time-limit"), log.event
    assert np.sqrt(np.mean(np.square(log.lateral_error_m))) < 0.08
    assert np.mean(log.speed_mps) > 0.5
    if algo == "ar-cadpg":
        m = policy.attention_map()
        assert m is not None and 0.0 <= m.min() and m.max() <= 1.0


def test_every_shipped_policy_file_loads_by_name_and_is_small():
    names = shipped_names()
    assert set(ALGORITHMS) <= set(names)
    for name in names:
        assert shipped_policy_path(name).stat().st_size < 5e6, name
        loaded = load_agent(name)
        assert {"actor", "encoder"} <= set(loaded.trained), name
        assert load_policy(name).name == name


@pytest.mark.parametrize("name,reality,bound", [("ddpg-car", "jetracer-stock", 0.025), ("ar-rdpg-car", "jetracer-stock", 0.025),
                                                ("ar-rdpg-car-dr", "jetracer-tatami", 0.03)])
def test_the_car_trained_policies_read_their_commands_and_keep_the_lane_through_a_cars_actuators(name, reality, bound):
    """``ddpg-car`` and ``ar-rdpg-car`` (scripts/train_car_policies.sh): trained through jetracer-stock's 80 ms
    dead time, lags, slew limit and play with their last four commands in the observation; ``ar-rdpg-car-dr``
    (scripts/train_dr_policies.sh ar-rdpg-car) the same through realities drawn around tatami. Each drives a held-out
    route through a car's actuators, and without its history (the commands it sent hidden from it) drives worse."""
    policy = load_policy(name)
    assert policy.agent.cfg.action_history == 4 and policy.history is not None

    def drive(p):
        env = LaneKeepingEnv(town="maple", friction=0.6, snow="heavy", max_episode_s=20.0, reality=reality)
        log = run_episode(env, p, seed=EVALUATION_SEED_BASE + 1000)
        env.close()
        return log

    log = drive(policy)
    assert log.event in ("goal", "time-limit"), log.event
    tracked = np.sqrt(np.mean(np.square(log.lateral_error_m)))
    assert tracked < bound and np.mean(log.speed_mps) > 0.5  # measured: ddpg-car 0.012, ar-rdpg-car 0.016, -dr 0.021 m
    policy.history.push = lambda action: None  # it never hears what it sent: zeros
    blind = drive(policy)
    assert blind.event == "departure" or np.sqrt(np.mean(np.square(blind.lateral_error_m))) > 2 * tracked
    if name == "ar-rdpg-car":  # the same algorithm trained on ideal actuators leaves this route's lane through them
        assert drive(load_policy("ar-rdpg")).event == "departure"


def test_the_road_pretrained_ar_cadpg_drives_worse_without_its_camera():
    """``ar-cadpg-road`` (scripts/train_road_policies.sh): its visual layers were fitted to the road before RL and
    kept fixed, so its image carries the road; a black frame costs it tracking on a held-out route, where the
    shipped ``ar-cadpg`` does not notice (docs/controllers.md: Table II's routes, +86 % RMSE black)."""
    from snowlane.sim.wrappers import ImageAblation

    def rmse(name, image):
        policy = load_policy(name)
        env = ImageAblation(LaneKeepingEnv(observation="image", width=policy.image_size, height=policy.image_size,
                                           town="maple", friction=0.6, snow="heavy", max_episode_s=20.0), image)
        log = run_episode(env, policy, seed=EVALUATION_SEED_BASE + 1000)
        env.close()
        assert log.event in ("goal", "time-limit"), (name, image, log.event)
        return float(np.sqrt(np.mean(np.square(log.lateral_error_m))))

    seen, blind = rmse("ar-cadpg-road", "camera"), rmse("ar-cadpg-road", "black")
    assert load_policy("ar-cadpg-road").agent.cfg.freeze_visual
    assert blind > 1.3 * seen, (seen, blind)
    shipped, shipped_blind = rmse("ar-cadpg", "camera"), rmse("ar-cadpg", "black")
    assert abs(shipped_blind - shipped) < 0.05 * shipped, (shipped, shipped_blind)
