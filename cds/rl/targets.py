"""TD targets, PER weights and the offline-RL constraints, as small pure functions.

Every function here is a line or two of maths; the tests check each one on a batch worked
out by hand (tests/rl/test_targets.py).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .bcq import bcq_mask  # noqa: F401  (part of this module's interface)

ERR_EMPTY_MASK = "next-action mask allows no action in {n} row(s) (first: row {row})"


def _check_mask(mask: torch.Tensor) -> None:
    ok = mask.any(dim=1)
    if not bool(ok.all()):
        bad = (~ok).nonzero().flatten()
        raise ValueError(ERR_EMPTY_MASK.format(n=int(bad.numel()), row=int(bad[0])))


def double_dqn_target(
    reward: torch.Tensor,  # (B,)
    terminal: torch.Tensor,  # (B,) 1.0 = no bootstrap
    q_next_online: torch.Tensor,  # (B, A)  Q(s', .; theta)
    q_next_target: torch.Tensor,  # (B, A)  Q(s', .; theta^-)
    gamma: float,
    mask: torch.Tensor | None = None,  # (B, A) bool, allowed next actions
) -> torch.Tensor:
    """y = r + gamma * (1 - terminal) * Q_target(s', argmax_a' Q_online(s', a')).

    The online net picks the next action, the target net values it (van Hasselt 2016;
    the paper's eq. 4 / Algorithm 1 line 8). ``mask`` restricts the argmax to allowed
    actions (the BCQ-style constraint).
    """
    if mask is not None:
        _check_mask(mask)
        q_next_online = q_next_online.masked_fill(~mask, float("-inf"))
    a_star = q_next_online.argmax(dim=1, keepdim=True)
    q_star = q_next_target.gather(1, a_star).squeeze(1)
    return reward + gamma * (1.0 - terminal) * q_star


def dqn_target(
    reward: torch.Tensor,
    terminal: torch.Tensor,
    q_next_online: torch.Tensor | None,  # unused; same signature as double_dqn_target
    q_next_target: torch.Tensor,
    gamma: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """y = r + gamma * (1 - terminal) * max_a' Q_target(s', a') (Mnih 2015, CleanRL dqn.py)."""
    if mask is not None:
        _check_mask(mask)
        q_next_target = q_next_target.masked_fill(~mask, float("-inf"))
    target_max = q_next_target.max(dim=1).values
    return reward + gamma * (1.0 - terminal) * target_max


class TDTerms(NamedTuple):
    target: torch.Tensor  # y_i, (B,), no gradient
    q_taken: torch.Tensor  # Q(s_i, a_i; theta), (B,)
    error: torch.Tensor  # delta_i = y_i - Q(s_i, a_i; theta), (B,)
    loss: torch.Tensor  # sum_i w_i delta_i^2 / B, a scalar


def td_terms(
    q_all: torch.Tensor,  # (B, A)  Q(s, .; theta)
    actions: torch.Tensor,  # (B,) int64
    reward: torch.Tensor,  # (B,)
    terminal: torch.Tensor,  # (B,) 1.0 = no bootstrap
    q_next_target: torch.Tensor,  # (B, A)  Q(s', .; theta^-)
    gamma: float,
    *,
    q_next_online: torch.Tensor | None = None,  # (B, A)  Q(s', .; theta): given = the double-DQN target
    mask: torch.Tensor | None = None,  # (B, A) bool, allowed next actions
    weights: torch.Tensor | None = None,  # (B,) importance weights; None = 1
) -> TDTerms:
    """The TD step of every learner and of the MSBE, in one place (CleanRL's dqn.py, inline):

        y     = double_dqn_target(...)  if q_next_online is given, else dqn_target(...)   (no grad)
        q_sa  = Q(s, .).gather(1, a)
        delta = y - q_sa
        loss  = sum_i w_i delta_i^2 / B
    """
    with torch.no_grad():
        if q_next_online is not None:
            y = double_dqn_target(reward, terminal, q_next_online, q_next_target, gamma, mask)
        else:
            y = dqn_target(reward, terminal, None, q_next_target, gamma, mask)
    q_sa = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
    td = y - q_sa
    sq = td.square()
    loss = (sq if weights is None else weights * sq).sum() / q_all.shape[0]
    return TDTerms(y, q_sa, td, loss)


def per_importance_weights(priorities_sampled: np.ndarray, total: float, n: int, beta: float) -> np.ndarray:
    """w_i = (n * P(i))^-beta / max_j w_j, with P(i) = p_i / total (Schaul et al. 2016).

    ``priorities_sampled`` are the stored p_i (already raised to alpha). The weights are
    normalised by the largest weight in the batch, so they lie in (0, 1].
    """
    prob = np.asarray(priorities_sampled, dtype=np.float64) / float(total)
    w = (n * prob) ** (-beta)
    return (w / w.max()).astype(np.float32)


def cql_penalty(q_all: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """mean_i( logsumexp_a Q(s_i, a) - Q(s_i, a_i) ) — the CQL(H) regulariser (Kumar 2020)."""
    q_data = q_all.gather(1, actions.long().unsqueeze(1)).squeeze(1)
    return (torch.logsumexp(q_all, dim=1) - q_data).mean()
