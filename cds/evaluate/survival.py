"""Survival of policies on the same test patients, by counterfactual rollouts.

Every policy is replayed from the same admissions, ``repeats`` times per patient, with a
generator started from the same seed; policies that draw random numbers (the clinician)
shift the stream, so the noise is shared only until their first draw. Proportions get 95%
Wilson intervals over episodes (episodes of one patient are correlated: the intervals are
optimistic about the patient population).
"""

from __future__ import annotations

import numpy as np
from statsmodels.stats.proportion import proportion_confint

from ..policy import ModelPolicy, SimulatorPolicy
from ..prepare.split import Split
from ..simulator.admissions import Admissions, admissions
from ..simulator.env import Rollout, SimConfig, rollout
from ..simulator.policies import ClinicianPolicy, OraclePolicy


def proportion(k: int, n: int) -> dict:
    lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
    return {"value": k / n if n else float("nan"), "ci": [float(lo), float(hi)], "n": int(n)}


def replay(policy, adm: Admissions, *, repeats: int = 1, seed: int = 0, config: SimConfig = SimConfig(),
           with_oracle: bool = False) -> Rollout:
    idx = np.tile(np.arange(len(adm)), repeats)
    eps = adm.take(idx)
    return rollout(policy, eps.params, eps.state, eps.demographics, np.random.default_rng(seed), config,
                   with_oracle=with_oracle)


def rollout_summary(r: Rollout) -> dict:
    n = len(r.died)
    steps = int(r.in_icu.sum())
    out = {
        "survival": proportion(int(r.survived.sum()), n),
        "tcr": proportion(int(r.discharged.sum()), n),
        "ss": proportion(steps - int(r.unsafe.sum()), steps),
        "er": {"value": float(r.critical.sum() / steps), "n": steps},
        "mean_return": float(r.returns.mean()),
        "episodes": n,
    }
    if r.oracle_actions is not None:
        agree = int(((r.actions == r.oracle_actions) & r.in_icu).sum())
        out["da"] = proportion(agree, steps)
    return out


def discounted_returns(r: Rollout, gamma: float) -> np.ndarray:
    """Per-episode discounted return G_i = sum_t gamma^t r_it (blocks after the exit pay 0)."""
    return r.rewards @ (gamma ** np.arange(r.rewards.shape[1]))


def simulator_metrics(cohort, split: Split, policy: ModelPolicy, opts) -> dict:
    """The run's policy, the clinician and the oracle replayed from the test admissions (the
    run's final figures), plus the run's policy from the *validation* admissions
    (``validation``): the figures a sweep or any other tuning must select on."""
    adm = admissions(cohort, split.test)
    pols = {opts.algo: SimulatorPolicy(policy), "clinician": ClinicianPolicy(), "oracle": OraclePolicy()}
    summaries = {name: rollout_summary(replay(p, adm, repeats=opts.eval_repeats, seed=opts.seed + 1))
                 for name, p in pols.items()}
    val_adm = admissions(cohort, split.val)
    val = rollout_summary(replay(SimulatorPolicy(policy), val_adm, repeats=opts.eval_repeats, seed=opts.seed + 1))
    return {
        "validation": {opts.algo: {m: val[m] for m in ("survival", "tcr", "ss", "er", "mean_return", "episodes")},
                       "patients": int(len(val_adm)),
                       "note": "validation patients: select on these, never on the test figures"},
        "survival": {k: s["survival"] for k, s in summaries.items()},
        "simulator": {k: {m: s[m] for m in ("tcr", "ss", "er", "mean_return", "episodes")} for k, s in summaries.items()},
        "evaluation": {"patients": int(len(adm)), "repeats": opts.eval_repeats,
                       "note": "counterfactual rollouts of the test patients, same admissions and seed for every policy"},
    }
