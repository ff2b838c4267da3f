"""Adaptive loss re-weighting across patient groups (`cds train --fairness-reweight`).

The paper (§4.4) names "adaptive loss re-weighting" without a formula. cds uses the
group-robust form of Sagawa et al. (2020): each transition's TD loss is multiplied by the
weight of its patient's group, and after every epoch the weights move towards the groups
the network fits worst:

    L_g  = mean |TD error| of group g over the epoch's sampled transitions
    q_g <- q_g * exp(eta * (L_g / L_bar - 1)),   L_bar = sum_g p_g L_g
    q_g <- clip(q_g, q_min, q_max),  then  q <- q / sum_g p_g q_g

with p_g the share of training transitions in group g, so the weights average 1 over the
data and the learning rate keeps its meaning. The weights multiply the PER importance
weights; the behaviour-cloning constraint is left as it is. A group with no sampled
transition in an epoch keeps its weight. The audit of the run reports the final weights
and each group's TD error over training (``metrics.json: fairness_reweight``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

ERR_ATTRIBUTE = "--fairness-attribute {value!r} is not a sensitive attribute of cohort {cohort!r}; valid: {choices}"


@dataclass(frozen=True)
class ReweightConfig:
    eta: float = 0.5  # step size of the multiplicative update
    q_min: float = 0.2
    q_max: float = 5.0

    def __post_init__(self):
        if not (self.eta > 0 and 0 < self.q_min <= 1 <= self.q_max):
            raise ValueError(f"ReweightConfig: need eta > 0 and 0 < q_min <= 1 <= q_max, got {self}")


def update_weights(q: np.ndarray, loss: np.ndarray, share: np.ndarray, seen: np.ndarray,
                   config: ReweightConfig = ReweightConfig()) -> np.ndarray:
    """One epoch's update of the group weights (pure; see the module docstring)."""
    q = np.asarray(q, float).copy()
    loss, share, seen = np.asarray(loss, float), np.asarray(share, float), np.asarray(seen, bool)
    if seen.any():
        l_bar = float((share[seen] * loss[seen]).sum() / share[seen].sum())
        if l_bar > 0:
            q[seen] *= np.exp(config.eta * (loss[seen] / l_bar - 1.0))
    q = np.clip(q, config.q_min, config.q_max)
    return q / float((share * q).sum())


class GroupReweighter:
    """Per-transition loss weights by group, adapted once per epoch.

    ``groups``: (N,) group index of each training transition; ``names``: the group labels.
    Used by :func:`cds.rl.loop.train_offline` through ``weights(idx)``, ``observe(idx,
    td_abs)`` and ``end_epoch(record)`` (which adds the weights to the epoch's record, so
    a resumed run restores them from its history with ``restore(history)``).
    """

    def __init__(self, groups: np.ndarray, names: Sequence[str], config: ReweightConfig = ReweightConfig()):
        self.groups = np.asarray(groups, np.int64)
        self.names = [str(n) for n in names]
        self.config = config
        k = len(self.names)
        counts = np.bincount(self.groups, minlength=k).astype(float)
        self.share = counts / counts.sum()
        self.q = np.ones(k)
        self._sum = np.zeros(k)
        self._n = np.zeros(k)

    def weights(self, idx: np.ndarray) -> np.ndarray:
        return self.q[self.groups[idx]].astype(np.float32)

    def observe(self, idx: np.ndarray, td_abs: np.ndarray) -> None:
        g = self.groups[idx]
        np.add.at(self._sum, g, np.asarray(td_abs, float))
        np.add.at(self._n, g, 1.0)

    def end_epoch(self, record: dict) -> None:
        seen = self._n > 0
        loss = np.where(seen, self._sum / np.maximum(self._n, 1), 0.0)
        record["group_td"] = {n: (float(v) if s else None) for n, v, s in zip(self.names, loss, seen)}
        self.q = update_weights(self.q, loss, self.share, seen, self.config)
        record["group_weights"] = dict(zip(self.names, self.q.tolist()))
        self._sum[:], self._n[:] = 0.0, 0.0

    def restore(self, history: list[dict]) -> None:
        for rec in reversed(history):
            if "group_weights" in rec:
                self.q = np.array([rec["group_weights"][n] for n in self.names], float)
                return


def stay_groups(stay_id: np.ndarray, stays, attribute: str) -> tuple[np.ndarray, list[str]]:
    """(group index per transition, group names) for the cohort's ``attribute``."""
    table = stays.set_index("stay_id")[attribute].astype(str)
    names = sorted(table.unique().tolist())
    code = {n: i for i, n in enumerate(names)}
    return np.array([code[v] for v in table.loc[np.asarray(stay_id)].tolist()], np.int64), names


def summary(history: list[dict], attribute: str) -> dict | None:
    """What metrics.json and the audit report about the re-weighting."""
    recs = [h for h in history if "group_weights" in h]
    if not recs:
        return None
    first = next((h["group_td"] for h in recs if h.get("group_td")), {})
    return {"attribute": attribute, "method": "group-robust TD-loss re-weighting (Sagawa et al. 2020)",
            "epochs": len(recs), "final_weights": recs[-1]["group_weights"],
            "td_first_epoch": first, "td_last_epoch": recs[-1]["group_td"]}
