"""Action-robust mixing of Tessler, Efroni & Mannor (ICML 2019), shared by every agent.

* NR-MDP: the executed action is ``(1 - alpha) a + alpha a_bar``; the critic target uses
  the mixed target action.
* PR-MDP: the adversary's action is executed with probability ``alpha``; the target is
  ``r + gamma [(1 - alpha) Q'(s', mu'(s')) + alpha Q'(s', mu_bar'(s'))]``.

Actor and adversary losses are both computed on the *same* state ``s`` (the reference
implementation scores the action for ``s'`` with the critic at ``s``; that is a bug).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

MIXINGS = ("nr", "pr")


def executed_action(agent: np.ndarray, adversary: np.ndarray | None, alpha: float, mixing: str,
                    rng: np.random.Generator) -> np.ndarray:
    """The action sent to the env while training (agent action already carries its noise)."""
    if adversary is None:
        return agent
    if mixing == "nr":
        return (1.0 - alpha) * agent + alpha * adversary
    if mixing == "pr":
        return adversary if rng.random() < alpha else agent
    raise ValueError(f"unknown mixing {mixing!r}: use one of {MIXINGS}")


def bootstrap_q(critic: Callable, z_next: torch.Tensor, a_next: torch.Tensor, abar_next: torch.Tensor | None,
                alpha: float, mixing: str) -> torch.Tensor:
    """Q'(s', .) of the target policies under the chosen mixing (plain DDPG without adversary)."""
    if abar_next is None:
        return critic(z_next, a_next)
    if mixing == "nr":
        return critic(z_next, (1.0 - alpha) * a_next + alpha * abar_next)
    return (1.0 - alpha) * critic(z_next, a_next) + alpha * critic(z_next, abar_next)


def td_target(reward: torch.Tensor, terminated: torch.Tensor, gamma: float, q_next: torch.Tensor) -> torch.Tensor:
    """y = r + gamma (1 - terminated) Q'; truncation still bootstraps."""
    return reward + gamma * (1.0 - terminated.float()) * q_next


def actor_loss(critic: Callable, z: torch.Tensor, a: torch.Tensor, abar: torch.Tensor | None,
               alpha: float, mixing: str) -> torch.Tensor:
    """Per-sample loss of the agent at state features ``z`` (maximise Q)."""
    if abar is None:
        return -critic(z, a)
    if mixing == "nr":
        return -critic(z, (1.0 - alpha) * a + alpha * abar.detach())
    return -(1.0 - alpha) * critic(z, a)


def adversary_loss(critic: Callable, z: torch.Tensor, a: torch.Tensor, abar: torch.Tensor,
                   alpha: float, mixing: str) -> torch.Tensor:
    """Per-sample loss of the adversary at the same ``z`` (minimise Q)."""
    if mixing == "nr":
        return critic(z, (1.0 - alpha) * a.detach() + alpha * abar)
    return alpha * critic(z, abar)



def behaviour_regularised(loss: torch.Tensor, action: torch.Tensor, recorded: torch.Tensor, behaviour: torch.Tensor,
                          bc_alpha: float, mask: torch.Tensor | None = None) -> torch.Tensor:
    """TD3+BC's actor objective per sample: ``lambda * loss + (pi(s) - a)^2``, the second term on the rows with
    ``behaviour`` 1 only.

    ``loss`` is the per-sample actor loss (-Q), (B,) or (B, T) for windows (``mask`` then marks real
    steps); ``action`` is pi(s) and ``recorded`` the commands, (..., A). ``lambda = bc_alpha / mean |Q|``
    keeps the two terms on one scale whatever the reward's. Average the result as the loss is averaged."""
    lam = bc_alpha / loss.abs().mean().detach().clamp_min(1e-6)
    w = behaviour.to(loss.dtype).reshape(behaviour.shape + (1,) * (loss.dim() - 1)).expand_as(loss)
    if mask is not None:
        w = w * mask
    sq = ((action - recorded) ** 2).sum(-1)
    # spread the behaviour term so that its mean over all samples is its mean over the behaviour samples
    share = w.sum().clamp_min(1.0) / (mask.sum().clamp_min(1.0) if mask is not None else loss.numel())
    return lam * loss + w * sq / share


def anchored_targets(recorded: torch.Tensor, anchor: torch.Tensor, behaviour: torch.Tensor | None) -> torch.Tensor:
    """The actions the actor is held near: the recorded command on rows of recorded data (``behaviour`` 1),
    the anchor policy's action elsewhere; (..., A)."""
    if behaviour is None:
        return anchor
    rows = behaviour.to(torch.bool).reshape(behaviour.shape + (1,) * (anchor.dim() - behaviour.dim()))
    return torch.where(rows, recorded, anchor)
