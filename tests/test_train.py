import csv
import json

import gymnasium
import numpy as np
import pytest
import torch

from snowlane.agents.registry import load_agent, load_policy
from snowlane.agents.train import TrainConfig, train
from snowlane.cli import main
from snowlane.sim.env import LaneKeepingEnv

TINY = dict(steps=240, learning_starts=120, eval_every=120, eval_episodes=1, eval_max_steps=40, progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ar-rdpg", "ar-cadpg"])
def test_train_writes_config_metrics_checkpoints_policy_and_curve(algo, tmp_path):
    res = train(TrainConfig(algo=algo, out=str(tmp_path), image_size=32, batch_size=8, **TINY))
    for name in ("config.json", "metrics.csv", "checkpoint.pt", "best.pt", "policy.pt", "training.png"):
        assert (tmp_path / name).exists(), name
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["agent"]["algo"] == algo and cfg["agent"]["gamma"] == 0.95 and cfg["agent"]["actor_lr"] == 2e-5
    assert res["bytes_per_transition"] == cfg["bytes_per_transition"]
    if algo == "ar-cadpg":
        assert res["bytes_per_transition"] >= 32 * 32 * 3
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [r["step"] for r in rows if r["kind"] == "eval"] == ["120", "240"]
    policy = load_policy(str(tmp_path / "policy.pt"))
    assert (tmp_path / "policy.pt").stat().st_size < (tmp_path / "checkpoint.pt").stat().st_size
    env = LaneKeepingEnv(observation=policy.observation, width=32, height=32)
    obs, _ = env.reset(seed=0)
    policy.reset()
    a = policy(obs)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)


@pytest.mark.parametrize("algo", ["ddpg", "ar-rdpg"])
def test_a_seed_gives_the_same_run_twice(algo, tmp_path):
    """Same seed, same machine: the same episodes, the same evaluations and the same weights (wall time aside);
    another seed a different run."""
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        train(TrainConfig(algo=algo, out=str(tmp_path / name), seed=seed, batch_size=16, **{**TINY, "steps": 360}))
        rows = list(csv.DictReader(open(tmp_path / name / "metrics.csv")))
        runs[name] = ([{k: v for k, v in r.items() if k != "wall_s"} for r in rows],
                      torch.load(tmp_path / name / "policy.pt", weights_only=True))
    (rows_a, pol_a), (rows_b, pol_b), (rows_c, _) = runs["a"], runs["b"], runs["c"]
    assert rows_a == rows_b and any(r["kind"] == "eval" for r in rows_a)
    flat = lambda d: {k: v for k, v in d.items() if isinstance(v, torch.Tensor)}  # noqa: E731
    tensors = [(k, v) for part in pol_a.values() if isinstance(part, dict) for k, v in flat(part).items()]
    assert tensors, "the policy file holds no tensors"
    for key, part in pol_a.items():
        if isinstance(part, dict):
            for k, v in flat(part).items():
                assert torch.equal(v, pol_b[key][k]), f"{key}.{k} differs between two runs of one seed"
    assert rows_a != rows_c


def test_resume_continues_from_the_checkpoint(tmp_path):
    train(TrainConfig(algo="ddpg", out=str(tmp_path / "a"), **TINY))
    res = train(TrainConfig(algo="ddpg", out=str(tmp_path / "a"), resume=str(tmp_path / "a" / "checkpoint.pt"),
                            **{**TINY, "steps": 360}))
    assert res["steps"] == 360
    rows = list(csv.DictReader(open(tmp_path / "a" / "metrics.csv")))
    assert [r["step"] for r in rows if r["kind"] == "eval"] == ["120", "240", "360"]
    with pytest.raises(ValueError, match="is ddpg, not ar-ddpg"):
        train(TrainConfig(algo="ar-ddpg", out=str(tmp_path / "b"), resume=str(tmp_path / "a" / "checkpoint.pt"),
                          **TINY))


@pytest.mark.slow
def test_train_cli_on_any_gymnasium_env_and_curves(tmp_path, capsys):
    assert main(["train", "ar-ddpg", "--env", "Pendulum-v1", "--steps", "300", "--learning-starts", "100",
                 "--eval-every", "150", "--eval-episodes", "1", "--out", str(tmp_path / "p"), "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 300
    assert main(["curves", str(tmp_path / "p"), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").exists()
    assert main(["curves", str(tmp_path / "nothing")]) == 2
    # the checkpoint carries Pendulum's spaces (3-D observation, torque in [-2, 2]), not the lane's
    loaded = load_agent(str(tmp_path / "p" / "policy.pt"))
    assert loaded.observation == "other" and loaded.env == "Pendulum-v1"
    assert {"actor", "critic", "adversary"} <= set(loaded.trained)
    policy = load_policy(str(tmp_path / "p" / "policy.pt"))
    env = gymnasium.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    a = policy(obs)
    assert a.shape == (1,) and -2.0 <= a[0] <= 2.0


def test_load_agent_keeps_the_critic_and_its_targets(tmp_path):
    train(TrainConfig(algo="ar-ddpg", out=str(tmp_path), **TINY))
    full = load_agent(str(tmp_path / "checkpoint.pt")).agent
    exported = load_agent(str(tmp_path / "policy.pt"))
    assert exported.trained == ("actor", "adversary", "critic", "encoder")
    for name in ("critic", "adversary", "target_critic", "target_actor"):
        a = exported.agent.nets[name].state_dict()
        b = full.nets[name.replace("target_", "")].state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), name


def test_bad_training_arguments(tmp_path, capsys):
    assert main(["train", "ddpg", "--env", "NoSuchEnv-v9", "--out", str(tmp_path)]) == 2
    assert "cannot make env 'NoSuchEnv-v9'" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["train", "ddpg", "--device", "cuda", "--out", str(tmp_path)]) == 2
        assert "no CUDA device" in capsys.readouterr().err
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(str(tmp_path / "missing.pt"))


def test_training_can_play_the_stock_jetracer_actuators(tmp_path, capsys):
    """--reality jetracer-stock: every training (and validation) episode has the stock servo's 80 ms dead time; a command
    held from rest moves the car's wheels only after it, where the plain twin steers at once."""
    from snowlane.agents.train import make_env

    def heading_after(cfg, steps):
        env = make_env(cfg).unwrapped
        env.reset(seed=3)
        yaw0 = env.state.yaw
        for _ in range(steps):
            env.step(np.array([1.0, 0.5], np.float32))
        return abs(env.state.yaw - yaw0), env.actuation

    plain, none = heading_after(TrainConfig(algo="ddpg", town="maple"), 2)
    stock, act = heading_after(TrainConfig(algo="ddpg", town="maple", reality="jetracer-stock"), 2)
    assert none is None and act is not None and act.profile.dead_time_s == pytest.approx(0.08)
    assert stock < 0.5 * plain  # two 33 ms periods: the stock car has hardly begun to turn
    assert main(["train", "ddpg", "--reality", "no-such-car", "--steps", "10", "--out", str(tmp_path)]) == 2
    assert "no-such-car" in capsys.readouterr().err
    assert main(["train", "ddpg", "--env", "Pendulum-v1", "--reality", "jetracer-stock", "--out", str(tmp_path)]) == 2
    assert "--reality apply to the snowlane env" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_train_prints_every_algorithm(capsys):
    assert main(["bench", "train", "--seconds", "0.3", "--forward-calls", "5", "--image-size", "32"]) == 0
    out = json.loads(capsys.readouterr().out)
    for algo in ("ddpg", "ar-ddpg", "ar-rdpg", "ar-cadpg", "ar-cadpg-fixed-visual", "ar-cadpg-fixed-visual-uncached"):
        assert out[algo]["updates_per_s"] > 0 and out[algo]["forward_ms"] > 0
    assert out["ar-cadpg-fixed-visual"]["cached_shifts"] == 4 and "cached_shifts" not in out["ar-cadpg"]
    assert out["ar-cadpg"]["image"] == "32x32" and out["ar-cadpg"]["encoder_flops_per_frame"] > 0


def test_action_history_is_what_the_policy_sent_in_training_and_when_it_drives(tmp_path):
    """A policy trained with --action-history reads its last commands, newest first, in agent units: the env's
    wrapper builds them in training, the loaded policy itself when it drives the plain env (as the car does),
    and both give the agent the same vectors for the same commands; ONNX Runtime reads them too."""
    from snowlane.agents.common import ActionHistoryObservation
    from snowlane.agents.onnx_policy import OnnxPolicy

    res = train(TrainConfig(algo="ddpg", out=str(tmp_path), action_history=3, reality="jetracer-stock", **TINY))
    assert res["steps"] == TINY["steps"]
    policy = load_policy(str(tmp_path / "policy.pt"))
    assert policy.agent.cfg.action_history == 3 and policy.agent.spec.vector_dim == 7 + 3 * 2
    seen = []
    act = policy.agent.act
    policy.agent.act = lambda obs, state, explore=False: (seen.append(np.array(obs)), act(obs, state, explore))[1]
    plain = LaneKeepingEnv(town="alder")
    wrapped = ActionHistoryObservation(LaneKeepingEnv(town="alder"), 3)
    obs, _ = plain.reset(seed=4)
    wobs, _ = wrapped.reset(seed=4)
    policy.reset()
    sent = []
    for _ in range(6):
        a = policy(obs)
        assert np.array_equal(seen[-1], wobs)  # the same vector the wrapper gives in training
        sent.append(a)
        obs, *_ = plain.step(a)
        wobs, *_ = wrapped.step(a)
    units = [2 * (a - policy.agent.low) / (policy.agent.high - policy.agent.low) - 1 for a in sent]
    assert np.allclose(wobs[7:], np.concatenate(units[::-1][:3]), atol=1e-6)  # newest first
    policy.reset()
    assert np.array_equal(policy.observe(obs)[7:], np.zeros(6, np.float32))  # a new episode forgets
    fast, torch_policy = OnnxPolicy(load_policy(str(tmp_path / "policy.pt"))), load_policy(str(tmp_path / "policy.pt"))
    obs, _ = plain.reset(seed=5)
    for _ in range(8):
        a, b = torch_policy(obs), fast(obs)
        assert np.abs(a - b).max() <= 1e-4
        obs, *_ = plain.step(a)
    assert np.allclose(fast.history.values, torch_policy.history.values, atol=1e-4)
    assert np.abs(fast.history.values).sum() > 0
    with pytest.raises(ValueError, match="--action-history 3"):
        train(TrainConfig(algo="ddpg", out=str(tmp_path / "b"), resume=str(tmp_path / "checkpoint.pt"),
                          **{**TINY, "steps": 360}))


def test_training_on_the_cars_inputs_makes_the_perceived_env():
    from snowlane.agents.train import make_env

    env = make_env(TrainConfig(algo="ddpg", inputs="perceived+map", action_history=2))
    cfg = env.unwrapped.config
    assert cfg.observation == "perceived" and cfg.map_in_junctions and not cfg.desnow
    assert env.observation_space.shape == (7 + 4,)
    env.close()
    image = make_env(TrainConfig(algo="ar-cadpg", inputs="perceived+map")).unwrapped.config
    assert image.observation == "image" and image.perceived_kinematics and image.map_in_junctions
    with pytest.raises(ValueError, match="inputs must be one of"):
        TrainConfig(inputs="perceived").validate()
    with pytest.raises(ValueError, match="snowlane env"):
        TrainConfig(env="Pendulum-v1", inputs="perceived+map").validate()


def test_aux_road_training_envs_carry_the_road_in_their_info_and_no_other_env_does():
    from snowlane.agents.train import make_env
    from snowlane.contract.observation import ROAD_AHEAD_KEY, ROAD_AHEAD_NAMES

    env = make_env(TrainConfig(algo="ar-cadpg", aux_road=1.0, image_size=32, action_history=2))
    assert env.reset(seed=0)[1][ROAD_AHEAD_KEY].shape == (len(ROAD_AHEAD_NAMES),)
    assert ROAD_AHEAD_KEY not in make_env(TrainConfig(algo="ar-cadpg", image_size=32)).reset(seed=0)[1]
    with pytest.raises(ValueError, match="road truth"):
        TrainConfig(algo="ar-cadpg", env="Pendulum-v1", aux_road=1.0).validate()
