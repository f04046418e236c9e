"""AR-RDPG: AR-DDPG with a recurrent encoder, trained on replayed windows with burn-in.

The paper's unit ``h_t = tanh(W_h h_{t-1} + W_o o_t + b)`` (GRU/LSTM as options) turns
the observation history into ``h_t``, shared by critic, actor and adversary; like the
feed-forward agents, the critic's TD loss trains it and the policies read it detached.
Each update samples windows of ``burn_in + sequence_length`` steps from single episodes:

1. run the encoder over the burn-in prefix without gradient (warms the state; the window
   starts from a zero state, which is exact at an episode's start);
2. run it over the window with gradient, and the target encoder over the whole window;
3. TD loss, actor and adversary losses over the window's real steps only (padding past the
   episode's end is masked), exactly as in :mod:`snowlane.agents.feedforward`, with CAPS's smoothness
   terms when asked for (``_smoothness``: consecutive steps of the window, and the window re-encoded from
   noisy observations).

While acting, the state is reset at every episode start (``initial_state``).
"""

from __future__ import annotations

import gymnasium as gym
import torch

from snowlane.agents import robust
from snowlane.agents.base import AgentBase
from snowlane.agents.common import ReplayBuffer
from snowlane.agents.config import AgentConfig
from snowlane.agents.networks import RecurrentEncoder


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


class RecurrentAgent(AgentBase):
    def __init__(self, cfg: AgentConfig, observation_space: gym.Space, action_space: gym.spaces.Box,
                 seed: int = 0, device: str = "cpu"):
        super().__init__(cfg, observation_space, action_space, seed, device)
        if self.spec.image_shape is not None:
            raise ValueError("the recurrent agent reads vector observations (use the perceived or state mode)")
        encoder = RecurrentEncoder(self.spec.vector_dim, cfg.recurrent_hidden, cfg.recurrent_cell)
        self._build(encoder)

    def initial_state(self):
        """Hidden state for a new episode (zeros)."""
        return self.nets["encoder"].initial_state(1, self.device)

    @torch.no_grad()
    def act(self, obs, state=None, explore: bool = False):
        """(action in [-1, 1], next hidden state); pass ``initial_state()`` at an episode's start."""
        if state is None:
            state = self.initial_state()
        _, vec = self._tensors(obs)
        h, state = self.nets["encoder"].step(vec, state)
        a = self.nets["actor"](h)[0].cpu().numpy()
        if not explore:
            return a, state
        a = self._explore(a)
        abar = self.nets["adversary"](h)[0].cpu().numpy() if self.cfg.adversary else None
        return robust.executed_action(a, abar, self.cfg.alpha, self.cfg.mixing, self.rng), state

    def _smoothness(self, obs, state, h, pi, mask, term) -> torch.Tensor:
        """CAPS (Mysore et al. 2021) over windows: ``smooth_temporal |mu(h_t) - mu(h_t+1)|^2`` on the window's
        consecutive real steps (not across a termination), plus ``smooth_spatial |mu(h_t) - mu(h~_t)|^2``, h~ the
        encoder's features of the same window (after the same burn-in state) with N(0, smooth_sigma) added to
        each normalised observation (its own commands, where the observation holds them, stay exact): a servo
        that slews slower than the policy asks follows a smooth policy, and an input error of that size moves
        the action little. Masked means; the features carry no gradient (the actor reads the encoder detached)."""
        cfg, n = self.cfg, self.nets
        total = pi.new_zeros(())
        if cfg.smooth_temporal:
            pair = mask * (1.0 - term.to(mask.dtype))
            nxt = n["actor"](h[:, 1:].detach())
            total = total + cfg.smooth_temporal * masked_mean(((pi - nxt) ** 2).sum(-1), pair)
        if cfg.smooth_spatial:
            burn = cfg.burn_in
            with torch.no_grad():
                window = obs[:, burn:]
                noisy, _ = n["encoder"](window + cfg.smooth_sigma * self._caps_noise(window), state)
            other = n["actor"](noisy[:, :-1])
            total = total + cfg.smooth_spatial * masked_mean(((pi - other) ** 2).sum(-1), mask)
        return total

    def update(self, replay: ReplayBuffer) -> dict[str, float]:
        cfg, n = self.cfg, self.nets
        burn, length = cfg.burn_in, cfg.sequence_length
        b = replay.sample_sequences(cfg.batch_size, burn + length, self.device)
        obs = self.norm(b.vector)  # (B, burn + L + 1, D)
        act, rew = b.action[:, burn:], b.reward[:, burn:]
        term, mask = b.terminated[:, burn:], b.mask[:, burn:]
        adv = cfg.adversary
        # 1. burn-in without gradient, then the window with it
        with torch.no_grad():
            _, state = n["encoder"](obs[:, :burn]) if burn else (None, None)
            h_target, _ = n["target_encoder"](obs)
        h, _ = n["encoder"](obs[:, burn:], state)  # (B, L + 1, H): features of o_burn .. o_T
        # 2. target over the window's next observations
        with torch.no_grad():
            z2 = h_target[:, burn + 1:]
            a2 = n["target_actor"](z2)
            abar2 = n["target_adversary"](z2) if adv else None
            q2 = robust.bootstrap_q(n["target_critic"], z2, a2, abar2, cfg.alpha, cfg.mixing)
            y = robust.td_target(rew, term, cfg.gamma, q2)
        z = h[:, :-1]
        q = n["critic"](z.detach() if self.freeze_policy else z, act)  # a frozen policy keeps its encoder too
        critic_loss = masked_mean((q - y) ** 2, mask)
        self._step("critic", critic_loss)
        out = {"critic_loss": critic_loss.item(), "q": masked_mean(q, mask).item()}
        if self.freeze_policy:
            self._update_targets()
            self.updates += 1
            return out
        # 3. actor and adversary on the same (detached) histories
        zd = z.detach()
        abar = n["adversary"](zd) if adv else None
        pi = n["actor"](zd)
        actor_loss = robust.actor_loss(n["critic"], zd, pi, abar, cfg.alpha, cfg.mixing)
        if self.anchor is not None:  # fine-tuning: stay near the recorded commands and the start policy
            with torch.no_grad():
                enc0 = self.anchor["encoder"]
                _, state0 = enc0(obs[:, :burn]) if burn else (None, None)
                pi0 = self.anchor["actor"](enc0(obs[:, burn:], state0)[0][:, :-1])
            actor_loss = robust.behaviour_regularised(actor_loss, pi, robust.anchored_targets(act, pi0, b.behaviour),
                                                      torch.ones(act.shape[0], device=act.device), cfg.bc_alpha, mask)
        elif b.behaviour is not None:  # fine-tuning on recorded commands: stay near them (TD3+BC)
            actor_loss = robust.behaviour_regularised(actor_loss, pi, act, b.behaviour, cfg.bc_alpha, mask)
        actor_loss = masked_mean(actor_loss, mask)
        if cfg.smooth_temporal or cfg.smooth_spatial:
            smooth = self._smoothness(obs, state, h, pi, mask, term)
            actor_loss = actor_loss / actor_loss.abs().detach().clamp_min(1e-6) + smooth
            out["smoothness"] = smooth.item()
        self._step("actor", actor_loss)
        out["actor_loss"] = actor_loss.item()
        if adv and self.updates % cfg.adversary_every == 0:
            adv_loss = masked_mean(robust.adversary_loss(n["critic"], zd, n["actor"](zd), n["adversary"](zd),
                                                         cfg.alpha, cfg.mixing), mask)
            self._step("adversary", adv_loss)
            out["adversary_loss"] = adv_loss.item()
        self._update_targets()
        self.updates += 1
        return out
