"""snowlane fine-tune: each method repairs a deliberately mis-trimmed policy from recorded drives."""

import json

import numpy as np
import pytest
import torch

from snowlane.agents.common import MixedReplay, load_checkpoint
from snowlane.agents.registry import load_agent, load_policy
from snowlane.cli import main
from snowlane.hil.record import RecordConfig, record
from snowlane.transfer.dataset import load
from snowlane.transfer.finetune import FineTuneConfig, RecordedObservations, _save, fine_tune, recorded_replay, to_agent_units

BIAS = 0.6  # pre-tanh steering bias: the mis-trimmed policy steers ~0.5 off at rest


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """One minute of the emulated driver in the twin, recorded as a car would (no excitation, light snow)."""
    out = tmp_path_factory.mktemp("ft-data")
    record(RecordConfig(reality="twin", manual=True, minutes=1.0, out=str(out), snow="light", hidden_markers=0,
                        desnow=False, seed=5, rrd=False, progress=False))
    return out


@pytest.fixture(scope="module")
def mistrimmed(tmp_path_factory):
    """The shipped DDPG with its steering output biased: it drives off the centre in every reality."""
    loaded = load_agent("ddpg")
    with torch.no_grad():
        loaded.agent.nets["actor"].net[-1].bias[0] += BIAS
    path = tmp_path_factory.mktemp("ft-policy") / "mistrimmed.pt"
    _save(loaded.agent, path, load_checkpoint(loaded.path), 0, with_training=False)
    return path


def _run(drives, mistrimmed, tmp_path, method, **kw):
    args = dict(policy=str(mistrimmed), out=str(tmp_path / method), method=method, calibrated="twin", inputs="truth",
                eval_routes=3, eval_max_s=12.0, progress=False, seed=1)
    cfg = FineTuneConfig(**{**args, **kw})
    return fine_tune(drives, cfg)


@pytest.mark.parametrize("method, kw", [("offline", {"steps": 2500, "eval_every": 2500}),
                                        ("hybrid", {"steps": 800, "eval_every": 800, "critic_warmup": 600}),
                                        ("twin", {"steps": 800, "eval_every": 800, "critic_warmup": 600}),
                                        # the twin playing the car's perception error, fitted on the recorded frames
                                        # against the labeller's labels (the hindsight fit's larger far-field
                                        # errors are more than 800 steps repair: it kept step 0)
                                        ("twin", {"steps": 800, "eval_every": 800, "critic_warmup": 600,
                                                  "inputs": "modelled", "perception_error_labels": "labeller"})])
def test_each_method_repairs_a_mistrimmed_policy(drives, mistrimmed, tmp_path, method, kw):
    r = _run(drives, mistrimmed, tmp_path, method, **kw)
    b, a = r["before"], r["after"]
    # scored closed loop on 3 held-out routes of the twin, as the car scores itself (its perceived inputs):
    # the mis-trimmed policy leaves the lane on 2 of them (measured: offline, hybrid then 0, twin 1)
    if kw.get("inputs") == "modelled":
        # scored in the twin playing the fitted perception error (it reads the offset smaller: no route failed
        # before); measured: perceived lateral RMS 8.9 -> 3.3 cm, car-side reward 248 -> 296, metres 33 -> 40
        assert a["perceived_lateral_rms_m"] < 0.6 * b["perceived_lateral_rms_m"], (b, a)
        assert a["car_reward"] > 1.1 * b["car_reward"] and a["failures"] <= b["failures"], (b, a)
    else:
        assert a["car_reward"] > 1.2 * b["car_reward"], (b, a)
        assert a["failures"] < b["failures"], (b, a)
        assert a["perceived_lateral_rms_m"] < 0.95 * b["perceived_lateral_rms_m"], (b, a)
    # the output is a policy in the shipped format, loadable without executing code
    ck = torch.load(r["out"], weights_only=True)
    assert {"encoder", "actor", "critic"} <= set(ck["nets"])
    assert load_policy(r["out"]).observation == "state"
    assert (tmp_path / method / "curves.png").stat().st_size > 0
    rep = json.loads((tmp_path / method / "report.json").read_text())
    assert rep["method"] == method and rep["data"]["held_out_drives"] >= 1
    # the policy returned is the one that scored best on the held-out routes, the input included
    assert rep["kept"]["keep"] == "best" and rep["kept"]["step"] in [h["step"] for h in rep["history"]]
    assert (a["failures"], a["metres"] < 0.9 * b["metres"], a["perceived_lateral_rms_m"]) <= \
        (b["failures"], False, b["perceived_lateral_rms_m"])  # --keep-by lateral, the default
    if kw.get("inputs") == "modelled":
        assert rep["perception_error"]["frames_labelled"] > 200
        assert (tmp_path / method / "perception_error.json").exists()


def test_the_behaviour_term_keeps_actions_near_the_data(drives, mistrimmed):
    """The offline update with TD3+BC's term ends nearer the recorded commands than the same update without it."""
    gaps = {}
    for bc in (True, False):
        loaded = load_agent(mistrimmed)
        agent = loaded.agent
        ds = load(drives)
        observe = RecordedObservations(agent, loaded.image_size)
        replay = recorded_replay(agent, ds.drives, observe, seed=0)
        mixed = MixedReplay(replay)
        agent.train_mode(True)
        for _ in range(800):
            if bc:
                agent.update(mixed)
            else:
                agent.update(replay)  # plain batches carry no behaviour rows
        agent.train_mode(False)
        d = ds.drives[0]
        idx = np.flatnonzero(d.has_frame)
        pred = np.stack([agent.act(d.inputs[i], None)[0] for i in idx])
        gaps[bc] = float(np.abs(pred[:, 0] - to_agent_units(agent, d.action[idx])[:, 0]).mean())
    assert gaps[True] < 0.7 * gaps[False], gaps


@pytest.mark.parametrize("algo", ["ddpg", "ar-rdpg"])
def test_the_anchor_keeps_the_actor_near_the_policy_it_started_as(drives, algo):
    """Updates that follow a fresh critic move the actor far from the trained policy; anchored, much less."""
    ds = load(drives)
    d = ds.drives[0]
    idx = np.flatnonzero(d.has_frame)[:300]

    def actions(agent):
        state = agent.initial_state() if hasattr(agent, "initial_state") else None
        out = []
        for i in idx:
            a, state = agent.act(d.inputs[i], state)
            out.append(a)
        return np.stack(out)

    drift = {}
    for anchored in (False, True):
        loaded = load_agent(algo)
        agent = loaded.agent
        start = actions(agent)
        replay = recorded_replay(agent, ds.drives, RecordedObservations(agent, loaded.image_size), seed=0)
        if anchored:
            agent.set_anchor()
        for g in agent.optims["actor"].param_groups:
            g["lr"] = 1e-3  # a large step, so that following the critic shows within a test
        agent.train_mode(True)
        for _ in range(150):
            agent.update(replay)  # no recorded-command rows: the anchor's actions are the whole behaviour term
        agent.train_mode(False)
        drift[anchored] = float(np.abs(actions(agent) - start).mean())
    assert drift[True] < 0.5 * drift[False], drift


def test_the_identifications_best_guesses_set_and_randomise_the_twin(drives, mistrimmed, tmp_path):
    """A field identify could only guess is driven at its guess and drawn over its range in the twin's episodes."""
    from snowlane.sim.reality import load_profile
    from snowlane.transfer.finetune import best_guesses

    profile = tmp_path / "calibrated.json"
    profile.write_text(load_profile("twin").to_json())
    report = tmp_path / "calibrated.report.json"
    assert best_guesses(str(profile)) == {} and best_guesses("twin") == {}  # no report beside: none
    report.write_text(json.dumps({"best_guesses": {"actuators.servo_rate": {"value": 11.0, "range": [5.5, 2.0]}}}))
    with pytest.raises(ValueError, match="servo_rate must have a value inside"):
        best_guesses(str(profile))
    from snowlane.transfer.finetune import guessed_profile

    with pytest.raises(ValueError, match="'actuators.servo_speed' names no field"):
        guessed_profile(load_profile("twin"), {"actuators.servo_speed": {"value": 1.0, "range": [0.0, 2.0]}})
    report.write_text(json.dumps({"best_guesses": {"actuators.servo_rate": {"value": 11.0, "range": [5.5, 22.0]}}}))
    r = _run(drives, mistrimmed, tmp_path, "twin", calibrated=str(profile), steps=60, eval_every=60, eval_routes=1,
             eval_max_s=3.0, critic_warmup=0)
    assert load_profile(r["calibrated"]).actuators.servo_rate == 11.0
    assert r["best_guesses"]["actuators.servo_rate"]["range"] == [5.5, 22.0]
    ranges = json.loads((tmp_path / "twin" / "ranges.json").read_text())
    assert ranges["actuators.servo_rate"] == [5.5, 22.0] and "actuators.dead_time_s" in ranges


def test_fine_tune_never_opens_a_truth_file(drives, mistrimmed, tmp_path, monkeypatch):
    import builtins

    opened = []
    real_open = builtins.open

    def spy(file, *a, **k):
        opened.append(str(file))
        return real_open(file, *a, **k)

    monkeypatch.setattr(builtins, "open", spy)
    _run(drives, mistrimmed, tmp_path, "offline", steps=50, eval_every=50, critic_warmup=10, eval_routes=0)
    assert opened and not [p for p in opened if p.endswith(".truth.mcap")]


def test_bad_inputs_say_what_is_wrong(tmp_path, drives, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["fine-tune", "ddpg", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no recordings" in capsys.readouterr().err
    torch.save({"config": "{}", "nets": {}}, tmp_path / "bogus.pt")
    assert main(["fine-tune", str(tmp_path / "bogus.pt"), "--data", str(drives), "--out", str(tmp_path / "o")]) == 2
    assert "error" in capsys.readouterr().err
    assert main(["fine-tune", "ddpg", "--data", str(drives), "--method", "magic"]) == 2
    assert "unknown fine-tuning method 'magic'" in capsys.readouterr().err
    # the recordings say their car perceived without the desnowing net: fine-tuning for a desnowing car is refused
    from snowlane.transfer.dataset import load

    said = load(drives, frames=False).car_desnowed()
    assert said and not any(said.values())
    assert main(["fine-tune", "ddpg", "--data", str(drives), "--out", str(tmp_path / "o"), "--desnow"]) == 2
    err = capsys.readouterr().err
    assert "driven without the desnowing net" in err and "--no-desnow" in err
    assert main(["fine-tune", "ar-rdpg", "--data", str(drives), "--smooth-sigma", "0"]) == 2
    assert "smooth_sigma not 0" in capsys.readouterr().err


def test_a_policy_of_another_observation_space_is_refused():
    import gymnasium as gym

    from snowlane.agents.config import preset
    from snowlane.agents.registry import make_agent

    agent = make_agent(preset("ddpg"), gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (1,)))
    with pytest.raises(ValueError, match="3-dim observation"):
        RecordedObservations(agent, 64)
    agent = make_agent(preset("ddpg", action_history=2), gym.spaces.Box(-1, 1, (7,)), gym.spaces.Box(-1, 1, (2,)))
    with pytest.raises(ValueError, match="7-dim observation"):  # a history policy reads 7 + 2 x 2
        RecordedObservations(agent, 64)


def test_a_policy_with_an_action_history_reads_the_recorded_commands_before_each_step(drives):
    """What the car's policy read when it drove: the commands of the answered steps before, newest first."""
    import gymnasium as gym

    from snowlane.agents.config import preset
    from snowlane.agents.registry import make_agent
    from snowlane.contract import observation as oc

    steer = gym.spaces.Box(np.array([-1, -1], np.float32), np.array([1, 1], np.float32))
    agent = make_agent(preset("ddpg", action_history=3), oc.action_history_space(oc.state_space(), 3, 2), steer)
    observe = RecordedObservations(agent, 64)
    d = next(d for d in load(drives).drives if d.has_frame.sum() > 10)
    idx = np.flatnonzero(d.has_frame)
    first, later = observe(d, int(idx[0])), observe(d, int(idx[5]))
    assert first.shape == (7 + 6,) and np.array_equal(first[7:], np.zeros(6))  # nothing sent before the first frame
    assert np.allclose(later[:7], d.inputs[idx[5]])
    assert np.allclose(later[7:], np.concatenate([d.action[idx[4]], d.action[idx[3]], d.action[idx[2]]]))
    replay = recorded_replay(agent, [d], observe, 0)
    assert np.allclose(replay.vector[5, 7:], later[7:])


def test_the_best_scored_policy_is_kept_and_restored():
    from snowlane.transfer.finetune import BestPolicy

    agent = load_agent("ddpg").agent
    actor = agent.nets["actor"].net[-1].bias

    def nudge(v):
        with torch.no_grad():
            actor[0] = v

    best = BestPolicy()
    nudge(0.1)
    assert best.offer(agent, 0, {"car_reward": 100.0, "failures": 2})
    nudge(0.2)
    assert not best.offer(agent, 100, {"car_reward": 500.0, "failures": 3})  # more failures lose, whatever the reward
    assert not best.offer(agent, 150, {"car_reward": 100.0, "failures": 2})  # a tie keeps the earlier policy
    assert not best.offer(agent, 175, {"offline_command_gap_steering": 0.1})  # no closed-loop score: not ranked
    nudge(0.3)
    assert best.offer(agent, 200, {"car_reward": 50.0, "failures": 1})
    nudge(0.4)
    assert best.offer(agent, 300, {"car_reward": 80.0, "failures": 1})
    nudge(0.9)
    best.restore(agent)
    assert best.step == 300 and float(actor[0].detach()) == pytest.approx(0.4)
    # by the perceived lateral RMS: among policies with as few failures that drove 90 % of the input's metres
    lat = BestPolicy("lateral")
    score = lambda rms, metres, failures=0, reward=100.0: {"car_reward": reward, "failures": failures,  # noqa: E731
                                                             "perceived_lateral_rms_m": rms, "metres": metres}
    assert lat.offer(agent, 0, score(0.04, 50.0))
    assert lat.offer(agent, 1, score(0.03, 46.0, reward=10.0))  # lower RMS wins, whatever the reward
    assert not lat.offer(agent, 2, score(0.01, 44.0))  # crawled: under 90 % of the input's 50 m
    assert not lat.offer(agent, 3, score(0.02, 60.0, failures=1))  # a failure loses first
    assert lat.offer(agent, 4, score(0.029, 55.0)) and lat.step == 4
    with pytest.raises(ValueError, match="keep_by must be one of"):
        BestPolicy("luck")


def test_a_policy_with_an_action_history_fine_tunes_in_the_calibrated_twin(drives, tmp_path):
    """ddpg-car (4 past commands) through the twin method: the rollouts and the held-out scoring read the history
    too, and the result is a policy of the same kind."""
    r = fine_tune(drives, FineTuneConfig(policy="ddpg-car", out=str(tmp_path), method="twin", calibrated="twin",
                                         inputs="truth", steps=300, eval_every=300, critic_warmup=100, eval_routes=1,
                                         eval_max_s=6.0, progress=False, seed=1, save_scored=True))
    assert r["before"]["failures"] == 0 and r["after"]["failures"] == 0 and r["after"]["metres"] > 4
    # --save-scored: every scored policy, the input's included, in the shipped format; the kept one is policy.pt's
    scored = {int(f.stem.split("-")[1]): torch.load(f, weights_only=True) for f in (tmp_path / "scored").glob("step-*.pt")}
    assert sorted(scored) == [h["step"] for h in r["history"]] == [0, 300]
    kept, start = torch.load(r["out"], weights_only=True), torch.load(load_agent("ddpg-car").path, weights_only=True)
    same = lambda a, b: all(torch.equal(a["nets"]["actor"][k], b["nets"]["actor"][k]) for k in a["nets"]["actor"])  # noqa: E731
    assert same(scored[0], start) and same(scored[r["kept"]["step"]], kept)
    assert not same(scored[300], start)  # the actor moved in 300 steps
    assert r["after"]["offline_command_gap_steering"] < 0.5  # scored on the recordings with their commands as history
    policy = load_policy(str(tmp_path / "policy.pt"))
    assert policy.agent.cfg.action_history == 4 and policy.agent.spec.vector_dim == 7 + 8
