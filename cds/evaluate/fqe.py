"""Fitted Q evaluation (Le et al. 2019) with d3rlpy's ``DiscreteFQE``.

FQE fits Q^pi by repeated regression on the logged transitions,

    Q(s_t, a_t) <- r_t + gamma * (1 - end_t) * Q'(s_{t+1}, pi(s_{t+1})),

with Q' a target network copied every ``target_update_interval`` steps. The evaluated
policy is any callable on a batch of observations; d3rlpy reads it through the one
method its FQE calls on the algorithm it evaluates (``impl.predict_best_action``), so
our policies (a trained model with its shield, a guideline, a d3rlpy baseline) need no
d3rlpy algorithm of their own.

``end_t`` marks the last row of every episode, deaths and discharges as well as the
horizon: the value estimated is the return up to the end of the observation window,
which is what a rollout of the simulator pays.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from ..threads import single_thread
from .d3rlpy_baselines import _quiet_import

ERR_UNENDED = "fit_fqe: the last row must end an episode (end[-1] == 1)"


class _PolicyAlgo:
    """The face of a d3rlpy algorithm that ``DiscreteFQE`` reads: ``impl.predict_best_action``."""

    def __init__(self, policy: Callable[[np.ndarray], np.ndarray]):
        self._policy = policy
        self.impl = self

    def predict_best_action(self, x):
        a = np.asarray(self._policy(x.detach().cpu().numpy()), dtype=np.int64)
        return torch.as_tensor(a, device=x.device)


def fit_fqe(obs: np.ndarray, action: np.ndarray, reward: np.ndarray, end: np.ndarray,
            policy: Callable[[np.ndarray], np.ndarray], *, n_actions: int, gamma: float = 0.99,
            steps: int = 5000, seed: int = 0, learning_rate: float = 1e-4, batch_size: int = 100,
            target_update_interval: int = 100):
    """Fit Q^policy on logged rows sorted by episode and step; ``end`` is 1 on each episode's last row.

    Returns the fitted ``d3rlpy.ope.DiscreteFQE`` (d3rlpy's defaults otherwise: a 256-256
    ReLU encoder, Adam, one critic).
    """
    d3rlpy = _quiet_import()
    end = np.asarray(end, dtype=np.float32)
    if len(end) == 0 or end[-1] != 1:
        raise ValueError(ERR_UNENDED)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=np.asarray(obs, dtype=np.float32), actions=np.asarray(action).reshape(-1, 1),
        rewards=np.asarray(reward, dtype=np.float32).reshape(-1, 1), terminals=end,
        action_space=d3rlpy.ActionSpace.DISCRETE, action_size=n_actions)
    d3rlpy.seed(seed)
    config = d3rlpy.ope.FQEConfig(learning_rate=learning_rate, batch_size=batch_size, gamma=gamma,
                                  target_update_interval=target_update_interval)
    fqe = d3rlpy.ope.DiscreteFQE(algo=_PolicyAlgo(policy), config=config, device="cpu:0")

    with single_thread():  # small matrices: one thread is the fastest on CPU (as in cds train)
        fqe.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
                logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=10**9)
    return fqe


def q_matrix(fqe, obs: np.ndarray, n_actions: int) -> np.ndarray:
    """(N, A) fitted Q(s, a) for every action."""
    x = np.asarray(obs, dtype=np.float32)
    return np.stack([fqe.predict_value(x, np.full(len(x), a, dtype=np.int64)) for a in range(n_actions)], axis=1)
