"""Regret of a policy's actions under one fixed planner, on a subsample of simulator episodes.

The planner (:func:`cds.simulator.policies.planner_values`) values every action of a block as
the expected discounted true reward of taking it and then following the simulator's heuristic
to the end of the 72-h episode, on the mean dynamics. The regret of an action is the planner's
best value minus the value of the action taken (>= 0); an action is epsilon-optimal when its
regret is at most :data:`EPSILON_OPTIMAL`. Because many actions tie (within 0.001 in most
clinician-visited states), agreement with the planner's lowest-index argmax
(``planner_agreement``, formerly DA) is kept only as a secondary figure (docs/metrics.md).
"""

from __future__ import annotations

import numpy as np

from ..simulator import physiology as phys
from ..simulator.env import SimConfig, rollout
from ..simulator.policies import planner_values

HORIZON_BLOCKS = SimConfig().max_steps
EPSILON_OPTIMAL = 0.01  # an action is epsilon-optimal when its planner regret is at most this


def planner_regret(r, params: phys.PatientParams, *, horizon: int = HORIZON_BLOCKS,
                   gamma: float = 0.99, epsilon: float = EPSILON_OPTIMAL) -> dict:
    """Per-block regret of the actions of a recorded rollout under the fixed planner
    (:func:`cds.simulator.policies.planner_values`: the true reward to the end of the 72-h
    episode, mean dynamics, the heuristic after the first action): max_a Q(s, a) - Q(s, a_taken)
    over the blocks in the ICU; with the share of epsilon-optimal actions and the share that
    equals the planner's lowest-index argmax (``planner_agreement``, the former DA)."""
    regrets, agree, per_episode = [], [], np.zeros(len(r.died))
    T = min(horizon, r.in_icu.shape[1])
    for t in range(T):
        idx = np.flatnonzero(r.in_icu[:, t])
        if not len(idx):
            break
        st = phys.LatentState(**{k: r.latent[k][idx, t] for k in phys.LATENT_NAMES})
        q = planner_values(st, params.take(idx), blocks_left=horizon - t, gamma=gamma)
        a = r.actions[idx, t]
        reg = q.max(axis=1) - q[np.arange(len(idx)), a]
        regrets.append(reg)
        agree.append(a == q.argmax(axis=1))
        per_episode[idx] += reg
    reg = np.concatenate(regrets) if regrets else np.zeros(0)
    ag = np.concatenate(agree) if agree else np.zeros(0, bool)
    return {"mean": float(reg.mean()) if len(reg) else None,
            "median": float(np.median(reg)) if len(reg) else None,
            "p90": float(np.percentile(reg, 90)) if len(reg) else None,
            "epsilon": epsilon, "epsilon_optimal": float((reg <= epsilon).mean()) if len(reg) else None,
            "planner_agreement": float(ag.mean()) if len(ag) else None,
            "actions": int(len(reg)), "episodes": int(len(r.died)),
            "_episode": (per_episode, r.in_icu[:, :T].sum(axis=1).astype(float))}


def regret_block(contenders, eps, *, k: int, seed: int, gamma: float, log=None) -> dict:
    """Planner regret (:func:`planner_regret`) of every contender (``.name``, ``.sim``) on the first
    ``k`` episodes of ``eps`` (a random subsample: the episodes were drawn at random), rolled out
    from the same admissions and seed over the 72-h horizon with the latent state recorded."""
    k = min(k, len(eps))
    if k == 0:
        return {}
    sub = eps.take(np.arange(k))
    out = {}
    for c in contenders:
        r = rollout(c.sim, sub.params, sub.state, sub.demographics, np.random.default_rng(seed),
                    SimConfig(max_steps=HORIZON_BLOCKS), record=True)
        out[c.name] = planner_regret(r, sub.params, gamma=gamma)
        out[c.name].pop("_episode")
    if log is not None:
        log("  regret per block: " + "  ".join(f"{n} {v['mean']:.4f}" for n, v in out.items()
                                              if v["mean"] is not None))
    return out
