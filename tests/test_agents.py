import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

from snowlane.agents import robust
from snowlane.agents.common import ObsSpec, ReplayBuffer, load_checkpoint, save_checkpoint, soft_update
from snowlane.agents.config import ALGORITHMS, preset
from snowlane.agents.feedforward import random_shift
from snowlane.agents.loop import OffPolicyLoop, evaluate
from snowlane.agents.networks import CNNAttentionEncoder, SpatialAttention, conv_flops, count_parameters
from snowlane.agents.registry import make_agent


class Target1D(gym.Env):
    """Drive x to 0: x' = clip(x + 0.25 a), r = -x^2, 20 steps. Optionally seen only through an image."""

    def __init__(self, image: bool = False):
        self.image = image
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        if image:
            self.observation_space = gym.spaces.Dict({
                "image": gym.spaces.Box(0, 255, (32, 32, 3), np.uint8),
                "kinematics": gym.spaces.Box(-1, 1, (1,), np.float32)})
        else:
            self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _obs(self):
        if not self.image:
            return np.array([self.x], np.float32)
        img = np.zeros((32, 32, 3), np.uint8)
        col = int(round((self.x + 1) / 2 * 31))
        img[:, max(col - 1, 0):col + 2] = 255
        return {"image": img, "kinematics": np.zeros(1, np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-1, 1)), 0
        return self._obs(), {}

    def step(self, action):
        self.x = float(np.clip(self.x + 0.25 * float(np.asarray(action)[0]), -1, 1))
        self.t += 1
        return self._obs(), -self.x ** 2, False, self.t >= 20, {}


def _fill(replay, env, steps, rng, policy=None):
    obs, _ = env.reset(seed=0)
    for k in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        replay.add(obs, a, r, nxt, term, trunc)
        obs = nxt if not (term or trunc) else env.reset(seed=k + 1)[0]


# ------------------------------------------------------------------ robust mixing mathematics
def _toy_critic(z, a):
    return z.sum(-1) + 2.0 * a.sum(-1)


def test_nr_and_pr_targets_on_hand_computed_numbers():
    z = torch.tensor([[1.0]])
    a, abar = torch.tensor([[0.5]]), torch.tensor([[-1.0]])
    # NR: Q(z, 0.9 * 0.5 + 0.1 * -1) = 1 + 2 * 0.35 = 1.7
    assert robust.bootstrap_q(_toy_critic, z, a, abar, 0.1, "nr").item() == pytest.approx(1.7)
    # PR: 0.9 Q(z, 0.5) + 0.1 Q(z, -1) = 0.9 * 2 + 0.1 * -1 = 1.7 as well for a linear critic; use a quadratic one
    quad = lambda z, a: z.sum(-1) + (a ** 2).sum(-1)  # noqa: E731
    assert robust.bootstrap_q(quad, z, a, abar, 0.1, "pr").item() == pytest.approx(0.9 * 1.25 + 0.1 * 2.0)
    assert robust.bootstrap_q(quad, z, a, abar, 0.1, "nr").item() == pytest.approx(1 + 0.35 ** 2)
    assert robust.bootstrap_q(quad, z, a, None, 0.1, "nr").item() == pytest.approx(1.25)
    y = robust.td_target(torch.tensor([1.0, 1.0]), torch.tensor([False, True]), 0.95, torch.tensor([2.0, 2.0]))
    assert y.tolist() == pytest.approx([1 + 0.95 * 2, 1.0])


def test_executed_action_mixing():
    rng = np.random.default_rng(0)
    a, abar = np.array([1.0, 0.0]), np.array([-1.0, 1.0])
    assert robust.executed_action(a, abar, 0.1, "nr", rng) == pytest.approx([0.8, 0.1])
    picks = [robust.executed_action(a, abar, 0.1, "pr", rng)[0] for _ in range(4000)]
    assert np.mean(np.array(picks) < 0) == pytest.approx(0.1, abs=0.02)


@pytest.mark.parametrize("mixing", ["nr", "pr"])
def test_adversary_update_lowers_q_and_actor_update_raises_it(mixing):
    torch.manual_seed(0)
    critic = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    q = lambda z, a: critic(torch.cat([z, a], -1)).squeeze(-1)  # noqa: E731
    z = torch.randn(64, 2)
    actor, adversary = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    mix = lambda: robust.bootstrap_q(q, z, torch.tanh(actor(z)), torch.tanh(adversary(z)), 0.1, mixing).mean()  # noqa
    before = mix().item()
    opt = torch.optim.SGD(adversary.parameters(), lr=0.5)
    for _ in range(20):
        opt.zero_grad()
        robust.adversary_loss(q, z, torch.tanh(actor(z)), torch.tanh(adversary(z)), 0.1, mixing).mean().backward()
        opt.step()
    after_adv = mix().item()
    assert after_adv < before
    opt = torch.optim.SGD(actor.parameters(), lr=0.5)
    for _ in range(20):
        opt.zero_grad()
        robust.actor_loss(q, z, torch.tanh(actor(z)), torch.tanh(adversary(z)), 0.1, mixing).mean().backward()
        opt.step()
    assert mix().item() > after_adv


def test_soft_update_is_polyak_averaging():
    src, tgt = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    expect = [0.1 * s + 0.9 * t for s, t in zip(src.parameters(), copy.deepcopy(tgt).parameters())]
    soft_update(tgt, src, 0.1)
    for e, t in zip(expect, tgt.parameters()):
        assert torch.allclose(e, t)


def test_random_shift_is_replicate_padding_and_a_crop_at_each_images_own_offset():
    rng = np.random.default_rng(0)
    hwc = torch.as_tensor(rng.integers(0, 256, (6, 10, 12, 3), dtype=np.uint8))
    for img in (hwc.permute(0, 3, 1, 2), hwc.permute(0, 3, 1, 2).contiguous()):  # the replay's view, and NCHW
        out = random_shift(img, 3, torch.Generator().manual_seed(5))
        off = torch.randint(0, 7, (6, 2), generator=torch.Generator().manual_seed(5))  # the offsets it drew
        padded = torch.nn.functional.pad(img.float(), (3, 3, 3, 3), mode="replicate")
        assert out.dtype == torch.float32 and out.shape == (6, 3, 10, 12)
        for i, (y, x) in enumerate(off.tolist()):
            assert torch.equal(out[i], padded[i, :, y:y + 10, x:x + 12])
        assert len({tuple(o) for o in off.tolist()}) > 1  # the images moved by different offsets
    assert random_shift(img, 0, torch.Generator()) is img


def test_kinematics_dropout_hides_d_and_phi_of_a_share_of_samples_in_both_observations():
    env = gym.make("snowlane/LaneKeeping-v0", observation="image", width=32, height=32)
    agent = make_agent(preset("ar-cadpg", kinematics_dropout=0.5, batch_size=400), env.observation_space,
                       env.action_space, seed=0)
    rb = ReplayBuffer(500, agent.spec, agent.action_dim, seed=0)
    _fill(rb, env, 300, np.random.default_rng(0))
    agent.fit_normalizer(rb)
    b = rb.sample(400, torch.device("cpu"))
    h = agent._hide_kinematics(b)
    hidden = (h.vector[:, 1:] == torch.as_tensor(agent.norm.mean[1:])).all(1)
    assert 0.4 < hidden.float().mean() < 0.6  # about half
    assert torch.equal(hidden, (h.next_vector[:, 1:] == torch.as_tensor(agent.norm.mean[1:])).all(1))
    assert torch.equal(h.vector[:, 0], b.vector[:, 0]) and torch.equal(h.vector[~hidden], b.vector[~hidden])
    assert torch.equal(h.image, b.image)
    agent.update(rb)  # trains with it
    with pytest.raises(ValueError, match="reads no image"):
        preset("ar-rdpg", kinematics_dropout=0.5)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        preset("ar-cadpg", kinematics_dropout=1.5)


# ------------------------------------------------------------------ replay
def test_replay_stores_each_frame_once_and_pairs_next_observations():
    env = Target1D(image=True)
    spec = ObsSpec.from_space(env.observation_space)
    rb = ReplayBuffer(1000, spec, 1, seed=0)
    _fill(rb, env, 100, np.random.default_rng(0))
    assert rb.size == 100 + 5  # 5 episodes of 20 steps: one extra final-observation row each
    assert rb.bytes_per_transition >= 32 * 32 * 3
    b = rb.sample(64, torch.device("cpu"))
    # next image column = this image column moved by 0.25 * action (the env's dynamics)
    col = lambda img: img[:, 0, 0, :].float().argmax(-1)  # noqa: E731  first lit column
    x0 = (col(b.image) + 1) / 31 * 2 - 1
    x1 = (col(b.next_image) + 1) / 31 * 2 - 1
    moved = torch.clamp(x0 + 0.25 * b.action[:, 0], -1, 1)
    assert torch.mean((torch.abs(x1 - moved) < 0.1).float()) > 0.9


def test_replay_draws_only_rows_with_a_successor_of_their_episode_through_wraps_and_partial_episodes():
    spec = ObsSpec.from_space(gym.spaces.Box(-1.0, 1.0, (1,), np.float32))
    rng = np.random.default_rng(1)
    rb = ReplayBuffer(97, spec, 1, seed=0)
    for step in range(400):  # episodes of 1-30 steps, some ended by termination, the last one still running
        ended = rng.random() < 0.06
        rb.add(np.array([step], np.float32), np.zeros(1, np.float32), 0.0, np.array([-step], np.float32),
               ended and rng.random() < 0.5, ended)
        if step in (0, 1, 50, 96, 97, 150, 399):
            i = np.arange(rb.size)  # the definition, row by row: not final, successor of the same episode
            j = (i + 1) % rb.capacity
            ok = i[~rb.is_final[i] & (rb.episode[j] == rb.episode[i]) & (j != rb.ptr)]
            assert np.array_equal(rb.valid_indices(), ok) and rb.transitions == len(ok)
            if len(ok):
                assert set(rb._draw(2000).tolist()) == set(ok.tolist())  # every valid row, and nothing else
    with pytest.raises(ValueError, match="no complete transition"):
        ReplayBuffer(4, spec, 1).sample(2, torch.device("cpu"))


def test_sequence_windows_never_cross_an_episode_boundary():
    env = Target1D()
    spec = ObsSpec.from_space(env.observation_space)
    rb = ReplayBuffer(500, spec, 1, seed=0)
    obs, _ = env.reset(seed=0)
    for ep in range(6):  # episode e has every observation equal to e (a marker)
        for t in range(20):
            o, nxt = np.array([ep], np.float32), np.array([ep], np.float32)
            rb.add(o, np.zeros(1, np.float32), 1.0, nxt, False, t == 19)
    b = rb.sample_sequences(64, 30, torch.device("cpu"))
    assert (b.mask.sum(1) <= 20).all() and (b.mask[:, 0] == 1).all()
    # real steps and every observation (padding clamped to the last real one) come from one episode
    assert (b.vector[:, :, 0] == b.vector[:, :1, 0]).all()
    assert (b.reward * (1 - b.mask) == 0).all()
    # masks are a prefix: once padding starts it never ends
    assert (b.mask[:, 1:] <= b.mask[:, :-1]).all()


def test_recurrent_state_resets_at_episode_start_and_burn_in_gets_no_gradient():
    env = Target1D()
    agent = make_agent(preset("ar-rdpg", burn_in=4, sequence_length=6, batch_size=8),
                       env.observation_space, env.action_space)
    s0 = agent.initial_state()
    assert float(s0.abs().sum()) == 0.0
    obs, _ = env.reset(seed=0)
    fresh, _ = agent.act(obs, agent.initial_state())
    state = agent.initial_state()
    for _ in range(15):  # a long history in a previous episode ...
        _, state = agent.act(np.array([0.9], np.float32), state)
    after, _ = agent.act(obs, agent.initial_state())  # ... does not leak into the next one
    assert np.array_equal(fresh, after)
    carried, _ = agent.act(obs, state)
    assert not np.allclose(fresh, carried)
    rb = ReplayBuffer(500, agent.spec, 1, seed=0)
    _fill(rb, env, 200, np.random.default_rng(0))
    calls = []
    enc = agent.nets["encoder"]
    orig = enc.forward

    def spy(seq, state=None):
        calls.append((seq.shape[1], torch.is_grad_enabled()))
        return orig(seq, state)

    enc.forward = spy
    agent.update(rb)
    assert (4, False) in calls and (7, True) in calls  # burn-in: 4 steps, no grad; window: 6 + next obs


@pytest.mark.parametrize("algo", ["ar-ddpg", "ar-rdpg", "ar-cadpg"])
def test_a_frozen_policy_keeps_its_encoder_while_the_critic_learns(algo):
    """The critic warm-up of fine-tuning: the actions must not move, though the critic shares the encoder."""
    env = Target1D(image=algo == "ar-cadpg")
    kw = {"burn_in": 2, "sequence_length": 4} if algo == "ar-rdpg" else {}
    agent = make_agent(preset(algo, batch_size=8, **kw), env.observation_space, env.action_space, seed=0)
    rb = ReplayBuffer(500, agent.spec, 1, seed=0)
    _fill(rb, env, 200, np.random.default_rng(0))
    policy = {k: copy.deepcopy(agent.nets[k].state_dict()) for k in ("encoder", "actor")}
    critic = copy.deepcopy(agent.nets["critic"].state_dict())
    agent.freeze_policy = True
    for _ in range(5):
        agent.update(rb)
    for k, before in policy.items():
        assert all(torch.equal(v, agent.nets[k].state_dict()[n]) for n, v in before.items()), k
    assert not all(torch.equal(v, agent.nets["critic"].state_dict()[n]) for n, v in critic.items())
    agent.freeze_policy = False
    agent.update(rb)  # and once it follows, a learnt encoder (AR-DDPG's is the identity) learns again
    assert algo == "ar-ddpg" or not all(torch.equal(v, agent.nets["encoder"].state_dict()[n]) for n, v in policy["encoder"].items())


def test_a_checkpoint_with_one_critic_group_resumes_with_the_encoder_group_of_its_own():
    """Checkpoints from before the encoder had an optimiser group of its own (one group: encoder + critic)."""
    env = Target1D()
    agent = make_agent(preset("ar-rdpg", burn_in=2, sequence_length=4, batch_size=8), env.observation_space,
                       env.action_space, seed=0)
    rb = ReplayBuffer(500, agent.spec, 1, seed=0)
    _fill(rb, env, 200, np.random.default_rng(0))
    agent.update(rb)
    d = agent.state_dict(with_training=True)
    assert [g["name"] for g in agent.optims["critic"].param_groups] == ["encoder", "critic"]
    old = copy.deepcopy(d)
    groups = old["optims"]["critic"]["param_groups"]
    merged = {k: v for k, v in groups[0].items() if k != "name"}
    old["optims"]["critic"]["param_groups"] = [{**merged, "params": [i for g in groups for i in g["params"]]}]
    other = make_agent(preset("ar-rdpg", burn_in=2, sequence_length=4, batch_size=8), env.observation_space,
                       env.action_space, seed=1)
    other.load_state_dict(old)
    mine, theirs = agent.optims["critic"].state_dict(), other.optims["critic"].state_dict()
    assert [len(g["params"]) for g in theirs["param_groups"]] == [len(g["params"]) for g in mine["param_groups"]]
    assert [g["name"] for g in other.optims["critic"].param_groups] == ["encoder", "critic"]
    assert all(torch.equal(mine["state"][i]["exp_avg"], theirs["state"][i]["exp_avg"]) for i in mine["state"])
    other.update(rb)  # and it trains on


# ------------------------------------------------------------------ networks
def test_attention_map_shape_and_range_and_nano_budget():
    enc = CNNAttentionEncoder((64, 64, 3), 3)
    z = enc(torch.randint(0, 255, (5, 3, 64, 64), dtype=torch.uint8), torch.zeros(5, 3))
    m = enc.last_attention
    assert z.shape == (5, enc.out_dim)
    assert m.shape == (5, *enc.feature_shape[1:]) and float(m.min()) >= 0 and float(m.max()) <= 1
    sa = SpatialAttention()
    f = torch.randn(2, 8, 6, 6)
    out, mm = sa(f)
    assert torch.allclose(out, f * mm[:, None])
    assert count_parameters(enc) < 500_000 and conv_flops(enc, (64, 64, 3)) < 20e6


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_actions_stay_inside_bounds(algo):
    image = algo == "ar-cadpg"
    env = Target1D(image=image)
    env.action_space = gym.spaces.Box(np.array([-2.0], np.float32), np.array([0.5], np.float32))
    agent = make_agent(preset(algo, noise_sigma=3.0), env.observation_space, env.action_space)
    obs, _ = env.reset(seed=0)
    state = agent.initial_state()
    for _ in range(50):
        a, state = agent.act(obs, state, explore=True)
        assert np.all(np.abs(a) <= 1.0)
        e = agent.to_env(a)
        assert np.all(e >= -2.0) and np.all(e <= 0.5)


def test_checkpoint_round_trip_loads_without_code(tmp_path):
    env = Target1D()
    agent = make_agent(preset("ar-ddpg"), env.observation_space, env.action_space, seed=3)
    save_checkpoint(tmp_path / "c.pt", agent.state_dict())
    other = make_agent(preset("ar-ddpg"), env.observation_space, env.action_space, seed=4)
    other.load_state_dict(load_checkpoint(tmp_path / "c.pt"))
    obs = np.array([0.3], np.float32)
    assert np.array_equal(agent.act(obs)[0], other.act(obs)[0])
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a PyTorch weights file"):
        load_checkpoint(tmp_path / "bad.pt")


# ------------------------------------------------------------------ learning
LEARN_BUDGET = {"ddpg": 1500, "ar-ddpg": 1500, "ar-rdpg": 1500, "ar-cadpg": 2000}


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGORITHMS)
def test_each_algorithm_learns_the_small_task(algo):
    """Seeded; lr 1e-3 for this tiny task. Random policy scores about -6.7, the optimum about -1.3."""
    torch.set_num_threads(1)
    env, eval_env = Target1D(image=algo == "ar-cadpg"), Target1D(image=algo == "ar-cadpg")
    agent = make_agent(preset(algo, actor_lr=1e-3, critic_lr=1e-3, batch_size=32), env.observation_space,
                       env.action_space, seed=0)
    before = evaluate(agent, eval_env, 10, 10_000, 20)["return"]
    rb = ReplayBuffer(10_000, agent.spec, 1, seed=0)
    # the training loop itself: 300 random steps (they fix the normaliser), then explore and update
    OffPolicyLoop(agent, env, rb, lambda k: 100 + k, random_until=300).run(300 + LEARN_BUDGET[algo])
    after = evaluate(agent, eval_env, 10, 10_000, 20)["return"]
    assert after > before + 2.0 and after > -3.0, (before, after)


def test_an_action_history_extends_the_vector_and_is_kept_newest_first():
    from snowlane.contract import observation as oc

    box = gym.spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 2.0], np.float32), dtype=np.float32)
    h = oc.ActionHistory(2, box)
    state = oc.state_space()
    assert oc.action_history_space(state, 2, 2).shape == (7 + 4,)
    image = oc.action_history_space(oc.image_space(8, 8), 2, 2)
    assert image["kinematics"].shape == (3 + 4,) and image["image"].shape == (8, 8, 3)
    h.push([1.0, 0.0])   # agent units: [1, -1]
    h.push([-1.0, 1.0])  # [-1, 0]
    assert h.values.tolist() == [-1.0, 0.0, 1.0, -1.0]
    h.push([0.0, 2.0])
    assert h.values.tolist() == [0.0, 1.0, -1.0, 0.0]  # the oldest is dropped
    h.replace([1.0, 1.0])  # the car sent something else for the newest
    assert h.values.tolist() == [1.0, 0.0, -1.0, 0.0]
    obs = h.observe({"image": np.zeros((8, 8, 3), np.uint8), "kinematics": np.ones(3, np.float32)})
    assert obs["kinematics"].tolist() == [1, 1, 1, 1, 0, -1, 0]
    with pytest.raises(ValueError, match="at least one step"):
        oc.ActionHistory(0, box)
    with pytest.raises(ValueError, match="action_history"):
        preset("ddpg", action_history=-1)


# ------------------------------------------------------------------ auxiliary road head
def test_the_road_head_learns_the_road_from_the_image_features_alone_and_travels_with_the_policy(tmp_path):
    from snowlane.agents.train import export_policy
    from snowlane.contract.observation import ROAD_AHEAD_KEY, ROAD_AHEAD_NAMES, road_ahead

    torch.set_num_threads(1)
    assert ROAD_AHEAD_KEY not in gym.make("snowlane/LaneKeeping-v0", observation="image", width=32,
                                          height=32).reset(seed=3)[1]  # only when asked for: it costs a fit a step
    env = gym.make("snowlane/LaneKeeping-v0", observation="image", width=32, height=32, road_ahead=True)
    obs, info = env.reset(seed=3)
    c = env.unwrapped.coefficients()
    assert np.allclose(info[ROAD_AHEAD_KEY], road_ahead(c, info["curvature_ahead"]))  # the frame's own road
    assert info[ROAD_AHEAD_KEY][0] == pytest.approx(c[0]) and info[ROAD_AHEAD_KEY][-1] == info["curvature_ahead"]
    agent = make_agent(preset("ar-cadpg", aux_road=1.0, batch_size=64, critic_lr=1e-3), env.observation_space,
                       env.action_space, seed=0)
    rb = ReplayBuffer(3000, agent.spec, agent.action_dim, seed=0, aux_dim=len(ROAD_AHEAD_NAMES))
    OffPolicyLoop(agent, env, rb, lambda k: 500 + k, random_until=800, aux_key=ROAD_AHEAD_KEY).run(800)
    rows = rb.aux[: rb.size]
    assert not np.isnan(rows).any()  # every observation, the episodes' last ones too, has its target
    # the replay pairs each observation with its own road: the centreline's offset under the car against d
    assert np.corrcoef(rows[:, 0], rb.vector[: rb.size, 1])[0, 1] < -0.8
    road, enc = agent.nets["road"], agent.nets["encoder"]
    # its gradient reaches the CNN and not the kinematics branch: the image alone must answer it
    b = rb.sample(64, torch.device("cpu"))
    enc.zero_grad()
    road.loss(agent._features(enc, b.image, b.vector, augment=False, visual=True)[1], b.aux).backward()
    assert enc.cnn[0].weight.grad.abs().sum() > 0 and enc.kin[0].weight.grad is None
    test = rb.sample(256, torch.device("cpu"))

    def r2():  # of the offsets 0.75-1.5 m ahead, on frames it trains on (what held-out frames give: docs/controllers.md)
        with torch.no_grad():
            p = road(agent._features(enc, test.image, test.vector, augment=False, visual=True)[1])
        return (1 - ((p - test.aux) ** 2).mean(0) / test.aux.var(0))[2:5].mean().item()

    before = r2()
    losses = [agent.update(rb)["road_loss"] for _ in range(300)]
    assert r2() > max(before, 0) + 0.3 and np.mean(losses[-20:]) < 0.7 * np.mean(losses[:20]), (before, r2())
    # the head is saved and loads with the policy; an agent without the option has none
    ck = tmp_path / "ck.pt"
    save_checkpoint(ck, {**agent.state_dict(), "env_steps": 800})
    export_policy(ck, tmp_path / "policy.pt")
    assert "road" in load_checkpoint(tmp_path / "policy.pt")["nets"]
    assert "road" not in make_agent(preset("ar-cadpg"), env.observation_space, env.action_space).nets
    with pytest.raises(ValueError, match="reads no image"):
        preset("ddpg", aux_road=1.0)


def test_mixing_recordings_without_targets_drops_the_auxiliary_term():
    from snowlane.agents.common import MixedReplay

    spec = ObsSpec.from_space(gym.spaces.Box(-1.0, 1.0, (1,), np.float32))
    off, on = ReplayBuffer(100, spec, 1, seed=0), ReplayBuffer(100, spec, 1, seed=1, aux_dim=2)
    for k in range(20):
        off.add(np.zeros(1), np.zeros(1), 0.0, np.zeros(1), False, k == 19)
        on.add(np.zeros(1), np.zeros(1), 0.0, np.zeros(1), False, k == 19, aux=[k, -k], next_aux=[0, 0])
    assert on.sample(8, torch.device("cpu")).aux.shape == (8, 2)
    b = MixedReplay(off, on).sample(8, torch.device("cpu"))
    assert b.aux is None and b.behaviour.tolist() == [1.0] * 4 + [0.0] * 4


def test_road_pretraining_fits_the_eyes_then_rl_leaves_them_fixed(tmp_path):
    from snowlane.agents.pretrain import _predict, collect_road_frames, cubic_from_offsets, pretrain_visual, r2_scores
    from snowlane.agents.train import TrainConfig, build_agent, make_env
    from snowlane.contract.observation import ROAD_AHEAD_STATIONS_M

    torch.set_num_threads(1)
    c = np.array([0.03, -0.1, 0.2, -0.05])
    x = np.asarray(ROAD_AHEAD_STATIONS_M)
    assert np.allclose(cubic_from_offsets(c[0] + x * (c[1] + x * (c[2] + x * c[3]))), c)
    env = gym.make("snowlane/LaneKeeping-v0", observation="image", width=64, height=64, road_ahead=True)
    data = collect_road_frames(env, 3000, lambda k: 700 + k, seed=0, max_episode_steps=400)
    assert data.images.shape == (3000, 64, 64, 3) and len(np.unique(data.episodes)) >= 7
    # the noisy driver holds the car off-centre (what a learning policy sees), mostly inside its lane (0.4 m)
    assert 0.02 < data.targets[:, 0].std() < 0.15 and np.median(np.abs(data.targets[:, 0])) < 0.1
    agent = make_agent(preset("ar-cadpg", freeze_visual=True, batch_size=32), env.observation_space,
                       env.action_space, seed=0)
    enc = agent.nets["encoder"]
    assert not any(p.requires_grad for p in enc.visual_parameters()) and enc.kin[0].weight.requires_grad
    fit = np.isin(data.episodes, [0, 1, 2])  # frames it will fit (episodes 0-2 are not all held out)
    images = torch.as_tensor(data.images).permute(0, 3, 1, 2)
    before = r2_scores(_predict(enc, agent.nets["road"], images, fit), data.targets[fit])
    report = pretrain_visual(enc, agent.nets["road"], data, epochs=4, seed=0)
    # it learns the road from the pixels (on 3 000 frames the fit does not carry to held-out episodes; 30 000 frames
    # give a held-out R² of 0.5-0.7: docs/controllers.md)
    fit &= ~np.isin(data.episodes, report["held_out_episodes"])
    after = r2_scores(_predict(enc, agent.nets["road"], images, fit), data.targets[fit])
    assert report["train_loss"][-1] < 0.8 * report["train_loss"][0]
    offsets = [k for k in after if k.startswith("y")]
    assert max(before.values()) < 0.05 and min(after["y0"], after["y0.375"]) > 0.2, (before, after)
    assert np.mean([after[k] for k in offsets]) > 0.15, after
    assert not any(p.requires_grad for p in enc.visual_parameters())
    # RL on top: the critic trains the fusion layers, the visual layers and their target stay as fitted
    agent.nets["target_encoder"].load_state_dict(enc.state_dict())
    rb = ReplayBuffer(2000, agent.spec, agent.action_dim, seed=0)
    OffPolicyLoop(agent, env, rb, lambda k: 800 + k, random_until=300).run(300)
    fixed = [p.clone() for p in enc.visual_parameters()]
    fuse0 = enc.fuse[0].weight.clone()
    for _ in range(5):
        agent.update(rb)
    assert all(torch.equal(a, b) for a, b in zip(fixed, enc.visual_parameters()))
    assert all(torch.equal(a, b) for a, b in zip(fixed, agent.nets["target_encoder"].visual_parameters()))
    assert not torch.equal(fuse0, enc.fuse[0].weight)
    with pytest.raises(ValueError, match="one or the other"):
        preset("ar-cadpg", freeze_visual=True, aux_road=1.0)
    with pytest.raises(ValueError, match="pretrain-road"):
        TrainConfig(algo="ddpg", pretrain_road=100).validate()
    # a run trained with a fixed, pretrained encoder resumes only as one
    ck = tmp_path / "ck.pt"
    save_checkpoint(ck, {**agent.state_dict(), "env_steps": 300})
    cfg = TrainConfig(algo="ar-cadpg", resume=str(ck))
    with pytest.raises(ValueError, match="pretrain-road"):
        build_agent(cfg, make_env(cfg))


def test_fixed_visual_features_are_computed_once_per_frame_and_update_as_the_pixels_do():
    from snowlane.agents.feedforward import shifted

    torch.set_num_threads(1)
    env = gym.make("snowlane/LaneKeeping-v0", observation="image", width=64, height=64)

    def agent_and_replay(**over):
        agent = make_agent(preset("ar-cadpg", freeze_visual=True, batch_size=16, **over), env.observation_space,
                           env.action_space, seed=0)
        rb = ReplayBuffer(400, agent.spec, agent.action_dim, seed=0)
        OffPolicyLoop(agent, env, rb, lambda k: 800 + k, random_until=10**9).run(150)
        agent.fit_normalizer(rb)
        return agent, rb

    # one unshifted variant: the cached features give the updates that the pixels give
    cached, rb_c = agent_and_replay(augment_shift_px=0, cached_shifts=1)
    pixels, rb_p = agent_and_replay(augment_shift_px=0, cached_shifts=0)
    for _ in range(4):
        out_c, out_p = cached.update(rb_c), pixels.update(rb_p)
        assert out_c.keys() == out_p.keys()
        assert all(np.isclose(out_c[k], out_p[k], rtol=1e-5, atol=1e-6) for k in out_c), (out_c, out_p)
    assert rb_p.visual is None and rb_c.visual.shape[1:] == (1, cached.nets["encoder"].visual[0].out_features)
    for a, b in zip(cached.nets["critic"].parameters(), pixels.nets["critic"].parameters()):
        assert torch.allclose(a, b, atol=1e-6)
    # each row is computed once, when first drawn; a row written again is computed anew
    known = rb_c.visual_known.copy()
    assert 0 < known.sum() <= 4 * 2 * 16 and rb_c.fill_visual(np.flatnonzero(known)) == 0
    obs, _ = env.reset(seed=5)
    row = rb_c.ptr
    rb_c.add(obs, np.zeros(2, np.float32), 0.0, obs, False, False)
    assert not rb_c.visual_known[row] and rb_c.fill_visual(np.array([row])) == 1
    # shifted variants: each is the fixed layers' features of one of the (2 pad + 1)^2 crops
    agent, rb = agent_and_replay(augment_shift_px=4, cached_shifts=4)
    agent.update(rb)
    rb.fill_visual(np.array([7]))
    assert rb.visual_known[7] and rb.bytes_per_transition > rb_p.bytes_per_transition
    img = torch.as_tensor(rb.image[7]).permute(2, 0, 1)[None].repeat(81, 1, 1, 1)
    offsets = torch.tensor([(y, x) for y in range(9) for x in range(9)])
    with torch.no_grad():
        every = agent.nets["encoder"].visual_features(shifted(img, 4, offsets))[0].numpy()
    nearest = [np.abs(every - v).max(axis=1).min() for v in rb.visual[7]]
    assert max(nearest) < 1e-5, nearest
    assert np.abs(rb.visual[7] - rb.visual[7][0]).max() > 1e-3  # not four copies of one crop
    with pytest.raises(ValueError, match="cached_shifts"):
        preset("ar-cadpg", freeze_visual=True, cached_shifts=-1)
    from snowlane.agents.train import TrainConfig
    with pytest.raises(ValueError, match="cached_shifts"):
        TrainConfig(algo="ar-cadpg", pretrain_road=100, cached_shifts=65).validate()


# ------------------------------------------------------------------ CAPS smoothness
def test_caps_terms_make_the_actor_less_sensitive_to_input_noise_and_to_the_next_step():
    torch.set_num_threads(1)
    env = Target1D()
    rb = ReplayBuffer(2000, ObsSpec.from_space(env.observation_space), 1, seed=0)
    _fill(rb, env, 600, np.random.default_rng(0))
    probe = rb.sample(512, torch.device("cpu"))
    gen = torch.Generator().manual_seed(7)

    def trained(**caps):
        agent = make_agent(preset("ddpg", actor_lr=1e-3, critic_lr=1e-3, batch_size=64, **caps),
                           env.observation_space, env.action_space, seed=0)
        agent.fit_normalizer(rb)
        outs = [agent.update(rb) for _ in range(200)]
        actor = lambda v: agent.nets["actor"](agent.norm(v))  # noqa: E731
        with torch.no_grad():
            noisy = probe.vector + 0.2 * agent.norm.std[0] * torch.randn(probe.vector.shape, generator=gen)
            spatial = (actor(probe.vector) - actor(noisy)).abs().mean().item()
            temporal = (actor(probe.vector) - actor(probe.next_vector)).abs().mean().item()
        return spatial, temporal, outs[-1]

    s0, t0, out0 = trained()
    s1, _, out1 = trained(smooth_spatial=100.0, smooth_sigma=0.2)  # weights against |Q| scaled to 1
    _, t2, out2 = trained(smooth_temporal=50.0)
    assert "smoothness" not in out0 and out1["smoothness"] >= 0 and out2["smoothness"] >= 0
    assert s1 < 0.5 * s0, (s0, s1)
    assert t2 < 0.5 * t0, (t0, t2)
    with pytest.raises(ValueError, match="smooth_sigma"):
        preset("ddpg", smooth_spatial=1.0, smooth_sigma=0.0)


def test_caps_terms_smooth_the_recurrent_actor_along_its_windows():
    """AR-RDPG's CAPS: the temporal term over consecutive steps of a replayed window, the spatial one over the
    window re-encoded from noisy observations; each makes its own difference smaller."""
    torch.set_num_threads(1)
    env = Target1D()
    rb = ReplayBuffer(2000, ObsSpec.from_space(env.observation_space), 1, seed=0)
    _fill(rb, env, 600, np.random.default_rng(0))
    gen = torch.Generator().manual_seed(7)
    probe = rb.sample_sequences(64, 10, torch.device("cpu"))
    noise = torch.randn(probe.vector.shape, generator=gen)

    def trained(**caps):
        agent = make_agent(preset("ar-rdpg", actor_lr=1e-3, critic_lr=1e-3, batch_size=16, burn_in=2,
                                  sequence_length=8, **caps), env.observation_space, env.action_space, seed=0)
        agent.fit_normalizer(rb)
        outs = [agent.update(rb) for _ in range(150)]
        enc, actor = agent.nets["encoder"], agent.nets["actor"]
        with torch.no_grad():
            obs = agent.norm(probe.vector)
            a = actor(enc(obs)[0])
            noisy = actor(enc(obs + 0.2 * noise)[0])
            real = probe.mask > 0  # (B, L): step t real, so observations t and t + 1 are
            temporal = (a[:, 1:] - a[:, :-1]).abs()[..., 0][real].mean().item()
            spatial = (a - noisy)[:, :-1].abs()[..., 0][real].mean().item()
        return spatial, temporal, outs[-1]

    s0, t0, out0 = trained()
    s1, _, out1 = trained(smooth_spatial=3000.0, smooth_sigma=0.2)  # measured: 0.0036 against 0.048
    _, t2, out2 = trained(smooth_temporal=3000.0)  # 0.0035 against 0.083
    assert "smoothness" not in out0 and out1["smoothness"] >= 0 and out2["smoothness"] >= 0
    assert s1 < 0.3 * s0, (s0, s1)
    assert t2 < 0.3 * t0, (t0, t2)
