"""d3rlpy's discrete offline algorithms as baselines, trained on the very same transitions.

They see the same featurized states, the same batch size and the same step budget as
our learner. Their other settings are d3rlpy's defaults (encoder 256-256, hard target
update every 8000 steps), except the learning rate, which matches our preset.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from ..rl.transitions import Transitions

D3RLPY_ALGOS = ("dqn", "doubledqn", "cql", "bcq", "bc")


def _quiet_import():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import d3rlpy
    return d3rlpy


def mdp_dataset(tr: Transitions, n_actions: int):
    d3rlpy = _quiet_import()
    return d3rlpy.dataset.MDPDataset(
        observations=tr.obs, actions=tr.action.reshape(-1, 1), rewards=tr.reward.reshape(-1, 1),
        terminals=tr.terminal.astype(np.float32), timeouts=tr.timeout.astype(np.float32),
        action_space=d3rlpy.ActionSpace.DISCRETE, action_size=n_actions)


def make_algo(name: str, *, batch_size: int = 64, learning_rate: float = 3e-4, gamma: float = 0.99):
    d3rlpy = _quiet_import()
    if name not in D3RLPY_ALGOS:
        raise ValueError(f"d3rlpy algorithm {name!r} is not one of {D3RLPY_ALGOS}")
    cfg = {
        "dqn": d3rlpy.algos.DQNConfig, "doubledqn": d3rlpy.algos.DoubleDQNConfig,
        "cql": d3rlpy.algos.DiscreteCQLConfig, "bcq": d3rlpy.algos.DiscreteBCQConfig,
        "bc": d3rlpy.algos.DiscreteBCConfig,
    }[name]
    kwargs = {"batch_size": batch_size, "learning_rate": learning_rate}
    if name != "bc":
        kwargs["gamma"] = gamma
    return cfg(**kwargs).create(device="cpu:0")


def fit(name: str, tr: Transitions, n_actions: int, *, steps: int, seed: int = 42, batch_size: int = 64,
        learning_rate: float = 3e-4, steps_per_epoch: int | None = None, callback=None):
    d3rlpy = _quiet_import()
    d3rlpy.seed(seed)
    algo = make_algo(name, batch_size=batch_size, learning_rate=learning_rate)
    algo.fit(mdp_dataset(tr, n_actions), n_steps=steps, n_steps_per_epoch=steps_per_epoch or steps,
             show_progress=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
             save_interval=10**9, callback=callback)
    return algo


class D3rlpyPolicy:
    """A fitted d3rlpy algorithm acting in the simulator on the run's featurized states."""

    deterministic = True

    def __init__(self, algo, featurizer):
        from ..cohort.catalog import VARIABLE_NAMES

        self.algo, self.featurizer = algo, featurizer
        self.cols = [VARIABLE_NAMES.index(f) for f in featurizer.features]

    def reset(self, view) -> None:
        pass

    def act(self, view, rng=None):
        x = self.featurizer.scale(view.obs_matrix()[:, self.cols])
        return np.asarray(self.algo.predict(x), dtype=np.int64), None


os.environ.setdefault("D3RLPY_LOG_LEVEL", "ERROR")
