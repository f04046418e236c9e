"""The off-policy loop that training and fine-tuning share, and its hooks.

The loop reads as the algorithm does: act (random actions until ``random_until``, then the
agent's exploring policy), step the env, store the transition, update the agent
``updates_per_step`` times per step. Everything else (metrics, evaluation, checkpoints, a
progress bar) is a :class:`Hook` (SB3's callbacks), so a new loop reuses them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from snowlane.contract.metrics import rmse

FAILURES = ("departure", "collision", "stall")
"""Episode ends that count as a failure."""


@dataclass
class EpisodeEnd:
    """One finished training episode."""

    step: int
    """Env steps taken when it ended."""
    ret: float
    rmse_m: float
    """Lateral RMSE (NaN for envs without a lateral error)."""
    length: int
    failed: bool


class Hook:
    """Called by :class:`OffPolicyLoop`; override what you need."""

    def on_episode(self, loop: OffPolicyLoop, end: EpisodeEnd) -> None: ...

    def on_step(self, loop: OffPolicyLoop) -> None: ...

    def on_end(self, loop: OffPolicyLoop) -> None: ...


@dataclass
class OffPolicyLoop:
    agent: object
    env: object
    replay: object
    episode_seed: object
    """Episode index -> env seed (see :mod:`snowlane.seeds`)."""
    random_until: int = 0
    """Env step before which actions are uniform random (and no update runs)."""
    fit_normalizer: bool = True
    """Fix the agent's observation scaling from the random steps when they end."""
    updates_per_step: float = 1.0
    update_after: int = 0
    """No update before this env step, though the agent acts from ``random_until`` (fine-tuning a trained
    policy: it drives at once, and learns once its replay holds a few transitions)."""
    hooks: list = field(default_factory=list)
    aux_key: str = ""
    """Info key of each observation's auxiliary targets, stored with it in the replay (empty: none)."""
    seed: int = 0
    """Seeds the random warm-up actions."""
    episode: int = 0
    """Index of the current episode (the first one's seed is ``episode_seed(episode)``)."""
    step: int = 0
    """Env steps done."""
    last: dict = field(default_factory=dict)
    """Latest figures for progress displays (hooks add theirs)."""

    def run(self, end_step: int) -> None:
        """Run from ``self.step`` to ``end_step`` env steps."""
        agent, env, replay = self.agent, self.env, self.replay
        rng = np.random.default_rng(self.seed)
        obs, info = env.reset(seed=self.episode_seed(self.episode))
        state = agent.initial_state()
        ret, errors, length, debt = 0.0, [], 0, 0.0
        aux_of = (lambda i: i.get(self.aux_key)) if self.aux_key else (lambda i: None)  # noqa: E731
        aux = aux_of(info)
        while self.step < end_step:
            if self.step < self.random_until:
                a = rng.uniform(-1, 1, agent.action_dim).astype(np.float32)
            else:
                a, state = agent.act(obs, state, explore=True)
            next_obs, r, term, trunc, info = env.step(agent.to_env(a))
            next_aux = aux_of(info)
            replay.add(obs, a, float(r), next_obs, term, trunc, aux=aux, next_aux=next_aux)
            ret, length, obs, aux = ret + float(r), length + 1, next_obs, next_aux
            if "lateral_error_m" in info:
                errors.append(info["lateral_error_m"])
            self.step += 1
            if term or trunc:
                self._episode_end(EpisodeEnd(self.step, ret, rmse(errors), length, info.get("event") in FAILURES))
                obs, info = env.reset(seed=self.episode_seed(self.episode))
                aux = aux_of(info)
                state = agent.initial_state()
                agent.reset_noise()
                ret, errors, length = 0.0, [], 0
            if self.step == self.random_until and self.fit_normalizer:
                agent.fit_normalizer(replay)
            if self.ready and self.step >= self.update_after:
                debt += self.updates_per_step
                while debt >= 1.0:
                    agent.update(replay)
                    debt -= 1.0
            for h in self.hooks:
                h.on_step(self)
        for h in self.hooks:
            h.on_end(self)

    @property
    def ready(self) -> bool:
        """Whether the agent has begun learning (it acts and updates)."""
        return self.step >= self.random_until

    def _episode_end(self, end: EpisodeEnd) -> None:
        self.last.update(ret=end.ret, rmse=end.rmse_m)
        self.episode += 1
        for h in self.hooks:
            h.on_episode(self, end)


def evaluate(agent, env, episodes: int, seed_base: int, max_steps: int) -> dict:
    """Deterministic actor, no adversary; mean return and, on the snowlane env, lateral RMSE and failures."""
    returns, rmses, failures = [], [], 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed_base + k)
        state = agent.initial_state()
        ret, errs = 0.0, []
        for _ in range(max_steps):
            a, state = agent.act(obs, state, explore=False)
            obs, r, term, trunc, info = env.step(agent.to_env(a))
            ret += float(r)
            if "lateral_error_m" in info:
                errs.append(info["lateral_error_m"])
            if term or trunc:
                failures += info.get("event") in FAILURES
                break
        returns.append(ret)
        if errs:
            rmses.append(rmse(errs))
    out = {"return": float(np.mean(returns)), "return_std": float(np.std(returns))}
    if rmses:
        out["rmse_m"] = float(np.mean(rmses))
        out["departures"] = failures
    return out
