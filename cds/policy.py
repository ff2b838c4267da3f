"""A trained model as a policy: greedy Q over the allowed actions, with the safety shield.

The shield reads the state in clinical units (charted values carried forward) and masks
the actions that break a safety rule; the behaviour constraint (BCQ-style, if the model
has one) masks actions the clinicians rarely took. Shield decisions are reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cohort.catalog import N_ACTIONS, VARIABLE_NAMES
from .errors import CdsInputError
from .simulator.safety import RULE_NAMES, unsafe_mask, violations


ERR_NONFINITE_Q = (
    "the model gives non-finite Q-values (NaN or infinity) for {n} state(s), first at row {row} (0-based); "
    "the weights or the inputs are damaged, so cds recommends nothing"
)


@dataclass
class Decision:
    actions: np.ndarray  # (N,) the recommendation
    q_values: np.ndarray  # (N, A)
    greedy: np.ndarray  # (N,) argmax Q before the shield
    overridden: np.ndarray  # (N,) the shield changed the action
    unsafe: np.ndarray  # (N, A) actions masked by the shield
    violations: np.ndarray  # (N, n_rules) rules the unshielded greedy action breaks


def shield_applies(features, n_actions: int) -> bool:
    """The safety rules speak of the sepsis domain's actions and catalog variables."""
    return n_actions == N_ACTIONS and set(VARIABLE_NAMES) <= set(features)


class ModelPolicy:
    def __init__(self, learner, featurizer, *, shield: bool = True):
        self.learner = learner
        self.featurizer = featurizer
        self.n_actions = learner.n_actions
        self.shield = shield and shield_applies(featurizer.features, self.n_actions)

    def values(self, clinical: np.ndarray) -> dict[str, np.ndarray]:
        return {name: clinical[:, i] for i, name in enumerate(self.featurizer.features)}

    def decide(self, clinical: np.ndarray, scaled: np.ndarray | None = None) -> Decision:
        """Recommend for states given in clinical units (and optionally already scaled)."""
        if scaled is None:
            scaled = self.featurizer.scale(clinical)
        q = self.learner.q_values(scaled)
        n = len(q)
        bad = ~np.isfinite(q).all(axis=1)
        if bad.any():
            raise CdsInputError(ERR_NONFINITE_Q.format(n=int(bad.sum()), row=int(np.flatnonzero(bad)[0])))
        allowed = self.learner.allowed_actions(scaled)
        allowed = np.ones_like(q, dtype=bool) if allowed is None else allowed.copy()
        qq = np.where(allowed, q, -np.inf)
        greedy = qq.argmax(axis=1)
        if self.shield:
            vals = self.values(clinical)
            unsafe = unsafe_mask(vals, self.n_actions)
            ok = allowed & ~unsafe
            none = ~ok.any(axis=1)  # every allowed action is unsafe: the shield outranks the behaviour constraint
            ok[none] = ~unsafe[none]
            none = ~ok.any(axis=1)  # every action is unsafe: no shield for that state
            ok[none] = allowed[none]
            actions = np.where(ok, q, -np.inf).argmax(axis=1)
            viol = violations(vals, greedy)
        else:
            unsafe = np.zeros_like(allowed)
            actions = greedy
            viol = np.zeros((n, len(RULE_NAMES)), bool)
        return Decision(actions, q, greedy, actions != greedy, unsafe, viol)


class SimulatorPolicy:
    """Adapter: lets a :class:`ModelPolicy` act in the vectorised simulator."""

    deterministic = True

    def __init__(self, policy: ModelPolicy):
        self.policy = policy
        self.cols = [VARIABLE_NAMES.index(f) for f in policy.featurizer.features]

    def reset(self, view) -> None:
        pass

    def act(self, view, rng=None):
        clinical = view.obs_matrix()[:, self.cols]
        return self.policy.decide(clinical).actions, None
