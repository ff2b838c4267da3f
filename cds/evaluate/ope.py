"""Off-policy evaluation on logged data: weighted importance sampling (WIS).

The evaluated policy is made stochastic, pi_e(a|s) = (1 - eps) 1[a = greedy] + eps / |A|,
so that trajectories where the clinician deviated keep a small, finite weight. The
behaviour probabilities are the logged ones; where a cohort has none, a multinomial
logistic regression fitted on the training split estimates them.
"""

from __future__ import annotations

import numpy as np

EPS = 0.01


def _per_episode(stay_id, reward, log_ratio, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """(discounted return G_i, log importance weight log w_i) of each episode; rows sorted by stay, step."""
    stay_id = np.asarray(stay_id)
    starts = np.r_[0, np.flatnonzero(stay_id[1:] != stay_id[:-1]) + 1]
    ep = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(stay_id)]))
    t = np.arange(len(stay_id)) - starts[ep]
    G = np.bincount(ep, weights=np.asarray(reward, float) * gamma**t)
    return G, np.bincount(ep, weights=np.asarray(log_ratio, float))


def _wis(G: np.ndarray, logw: np.ndarray) -> tuple[float, np.ndarray]:
    w = np.exp(logw - logw.max())
    return float((w * G).sum() / w.sum()), w


def wis(stay_id, reward, pi_e, pi_b, gamma: float = 0.99) -> dict:
    """Trajectory-wise WIS: sum_i w_i G_i / sum_i w_i with w_i = prod_t pi_e / pi_b."""
    G, logw = _per_episode(stay_id, reward, np.log(pi_e) - np.log(pi_b), gamma)
    est, w = _wis(G, logw)
    return {"wis": est, "ess": float(w.sum() ** 2 / (w**2).sum()), "episodes": int(len(G)),
            "behaviour_return": float(G.mean()), "max_weight_share": float(w.max() / w.sum())}


def wis_bootstrap(stay_id, reward, pi_e, pi_b, gamma: float = 0.99, n_boot: int = 1000, seed: int = 0) -> dict:
    """WIS with a 95% percentile interval from resampling episodes."""
    base = wis(stay_id, reward, pi_e, pi_b, gamma)
    G, logw = _per_episode(stay_id, reward, np.log(pi_e) - np.log(pi_b), gamma)
    idx = np.random.default_rng(seed).integers(0, len(G), (n_boot, len(G)))
    lw = logw[idx]
    w = np.exp(lw - lw.max(axis=1, keepdims=True))
    est = (w * G[idx]).sum(axis=1) / w.sum(axis=1)
    base["ci"] = [float(np.percentile(est, 2.5)), float(np.percentile(est, 97.5))]
    base["n_boot"] = n_boot
    return base


def behaviour_probs(prep, cohort, split: str = "test") -> np.ndarray:
    """Logged behaviour probability of each action in ``split``; estimated if not logged."""
    tr = prep.of(split)
    bp = tr.behaviour_prob.astype(float)
    if np.isfinite(bp).all() and (bp > 0).all():
        return bp
    from sklearn.linear_model import LogisticRegression

    clf = LogisticRegression(max_iter=300)
    clf.fit(prep.train.obs, prep.train.action)
    proba = np.full((len(tr), cohort.n_actions), 1e-6)
    proba[:, clf.classes_] = np.maximum(clf.predict_proba(tr.obs), 1e-6)
    return proba[np.arange(len(tr)), tr.action]


def wis_summary(prep, policy, cohort, split: str = "test", gamma: float = 0.99) -> dict:
    tr = prep.of(split)
    clinical = prep.featurizer.unscale(tr.obs)
    actions = policy.decide(clinical, tr.obs).actions
    A = cohort.n_actions
    pi_e = np.where(actions == tr.action, 1 - EPS + EPS / A, EPS / A)
    pi_b = behaviour_probs(prep, cohort, split)
    out = wis_bootstrap(tr.stay_id, tr.reward, pi_e, pi_b, gamma)
    out["estimator"] = "trajectory-wise WIS, eps-greedy evaluation policy (eps=0.01)"
    out["behaviour_probs"] = "logged" if np.isfinite(tr.behaviour_prob).all() else "estimated (logistic regression)"
    return out


