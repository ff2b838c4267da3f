"""Small data sets for the learner tests (also imported by the checkpoint child process)."""

from __future__ import annotations

import numpy as np

from cds.rl import Transitions


def make_transitions(n: int = 256, n_features: int = 6, n_actions: int = 4, seed: int = 0) -> Transitions:
    """Random transitions with some terminals and timeouts."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, n_features)).astype(np.float32)
    terminal = (rng.random(n) < 0.1).astype(np.float32)
    timeout = (rng.random(n) < 0.05) & (terminal == 0)
    return Transitions(
        obs=obs,
        action=rng.integers(0, n_actions, n).astype(np.int64),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=np.roll(obs, -1, axis=0),
        terminal=terminal,
        timeout=timeout,
        behaviour_prob=np.full(n, np.nan, np.float32),
        stay_id=(np.arange(n) // 8).astype(np.int64),
        step=(np.arange(n) % 8).astype(np.int64),
    )


# 2-state MDP, gamma = 0.9, one-hot observations:
#   s0 --a0--> s1, r = 0        s0 --a1--> end, r = 0.5
#   s1 --a0--> end, r = 1       s1 --a1--> end, r = 0
# so Q*(s1) = (1, 0) and Q*(s0) = (0.9 * 1, 0.5) = (0.9, 0.5).
TWO_STATE_GAMMA = 0.9
TWO_STATE_Q = np.array([[0.9, 0.5], [1.0, 0.0]], dtype=np.float32)


def two_state_mdp(copies: int = 64) -> Transitions:
    s0, s1 = [1.0, 0.0], [0.0, 1.0]
    rows = [  # obs, action, reward, next_obs, terminal
        (s0, 0, 0.0, s1, 0.0),
        (s0, 1, 0.5, s0, 1.0),
        (s1, 0, 1.0, s1, 1.0),
        (s1, 1, 0.0, s1, 1.0),
    ] * copies
    n = len(rows)
    return Transitions(
        obs=np.array([r[0] for r in rows], np.float32),
        action=np.array([r[1] for r in rows], np.int64),
        reward=np.array([r[2] for r in rows], np.float32),
        next_obs=np.array([r[3] for r in rows], np.float32),
        terminal=np.array([r[4] for r in rows], np.float32),
        timeout=np.zeros(n, bool),
        behaviour_prob=np.full(n, 0.5, np.float32),
        stay_id=np.arange(n, dtype=np.int64),
        step=np.zeros(n, np.int64),
    )
