"""Off-policy evaluation on logged data: WIS, FQE and weighted doubly robust (WDR).

The evaluated policy is made stochastic, pi_e(a|s) = (1 - eps) 1[a = greedy] + eps / |A|,
so that trajectories where the clinician deviated keep a small, finite weight. The
behaviour probabilities are the logged ones; where a cohort has none, a multinomial
logistic regression fitted on the training split estimates them.

:func:`ope_estimates` gives, per policy, trajectory-wise WIS with its weight diagnostics,
FQE (d3rlpy's ``DiscreteFQE``, cds/evaluate/fqe.py) and WDR with FQE's Q as the model,
each with a bootstrap 95% interval over episodes. docs/metrics.md defines them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import numpy as np
from sklearn.linear_model import LogisticRegression

from ..progress import progress
from .fqe import fit_fqe, q_matrix

EPS = 0.01
CI_LEVEL = 95.0


def _episode_index(stay_id) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(episode number of each row, step t within its episode, first row of each episode); rows sorted."""
    stay_id = np.asarray(stay_id)
    starts = np.r_[0, np.flatnonzero(stay_id[1:] != stay_id[:-1]) + 1]
    ep = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(stay_id)]))
    return ep, np.arange(len(stay_id)) - starts[ep], starts


def _per_episode(stay_id, reward, log_ratio, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """(discounted return G_i, log importance weight log w_i) of each episode; rows sorted by stay, step."""
    ep, t, _ = _episode_index(stay_id)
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




# ---- weight diagnostics -------------------------------------------------------------------

def weight_diagnostics(logw: np.ndarray, matched: np.ndarray | None = None) -> dict:
    """How much of the data a trajectory-wise IS estimate really rests on.

    ``ess`` = (sum w)^2 / sum w^2 (Kong 1992); ``ess_share`` = ess / n; ``max_weight_share`` and
    ``top10_weight_share``: the share of the total weight held by the heaviest episode and by the
    heaviest 10; ``match_share``: episodes in which the logged action equals the (unsoftened)
    policy's at every step, i.e. those with a nonzero weight under the deterministic policy.
    """
    logw = np.asarray(logw, float)
    w = np.exp(logw - logw.max())
    total = w.sum()
    out = {"ess": float(total**2 / (w**2).sum()), "n_episodes": int(len(w))}
    out["ess_share"] = out["ess"] / len(w)
    out["max_weight_share"] = float(w.max() / total)
    out["top10_weight_share"] = float(np.sort(w)[-10:].sum() / total)
    if matched is not None:
        out["match_share"] = float(np.mean(matched))
    return out


# ---- doubly robust -------------------------------------------------------------------------

def _padded(stay_id, *cols) -> tuple[np.ndarray, ...]:
    """Per-row columns -> (n_episodes, T) arrays; steps after an episode's end are 0."""
    ep, t, _ = _episode_index(stay_id)
    shape = (int(ep.max()) + 1, int(t.max()) + 1)
    out = []
    for c in cols:
        a = np.zeros(shape)
        a[ep, t] = np.asarray(c, float)
        out.append(a)
    return tuple(out)


def _dr_padded(R, Q, V, L, gamma: float, weighted: bool) -> np.ndarray:
    """DR over the episode axis (-2) of (..., n, T) arrays; L = cumulative log ratio log rho_{0:t}."""
    n, T = R.shape[-2:]
    if weighted:
        m = L.max(axis=-2, keepdims=True)
        e = np.exp(L - m)
        w = e / e.sum(axis=-2, keepdims=True)
    else:
        w = np.exp(L) / n
    w_prev = np.concatenate([np.full(w.shape[:-1] + (1,), 1.0 / n), w[..., :-1]], axis=-1)
    disc = gamma ** np.arange(T)
    return ((w * (R - Q) + w_prev * V) * disc).sum(axis=(-2, -1))


def doubly_robust(stay_id, reward, pi_e, pi_b, q_logged, v, *, gamma: float = 0.99, weighted: bool = True,
                  n_boot: int = 0, seed: int = 0) -> dict:
    """Per-decision doubly robust estimate (Jiang & Li 2016; weighted: WDR, Thomas & Brunskill 2016).

    DR = sum_t gamma^t sum_i [ w_t^i (r_t^i - Q(s_t^i, a_t^i)) + w_{t-1}^i V(s_t^i) ],
    rho_{0:t}^i = prod_{k<=t} pi_e(a_k|s_k) / pi_b(a_k|s_k), w_{-1}^i = 1/n, and
    w_t^i = rho_{0:t}^i / n (DR) or rho_{0:t}^i / sum_j rho_{0:t}^j (WDR). After an episode ends,
    r = Q = V = 0 and rho stays constant. With Q = V = 0 it is per-decision (W)IS; with the exact
    Q of a deterministic MDP every episode contributes V(s_0).
    ``q_logged`` = Q(s_t, a_t) at the logged action, ``v`` = sum_a pi_e(a|s_t) Q(s_t, a).
    """
    logr = np.log(np.asarray(pi_e, float)) - np.log(np.asarray(pi_b, float))
    R, Q, V, lr = _padded(stay_id, reward, q_logged, v, logr)
    L = np.cumsum(lr, axis=1)
    out = {"dr": float(_dr_padded(R, Q, V, L, gamma, weighted)), "weighted": weighted}
    if n_boot:
        idx = np.random.default_rng(seed).integers(0, len(R), (n_boot, len(R)))
        est = np.concatenate([_dr_padded(R[b], Q[b], V[b], L[b], gamma, weighted) for b in np.array_split(idx, max(1, n_boot // 50))])
        out["ci"] = _percentile_ci(est)
    return out


def _percentile_ci(est: np.ndarray) -> list[float]:
    a = (100.0 - CI_LEVEL) / 2
    return [float(np.percentile(est, a)), float(np.percentile(est, 100.0 - a))]


# ---- all estimators for a set of policies ----------------------------------------------------

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _sorted(tr):
    """Row order by (stay_id, step) of a Transitions object."""
    return np.lexsort((tr.step, tr.stay_id))


def soft_probs(actions: np.ndarray, n_actions: int, eps: float = EPS) -> np.ndarray:
    """(N, A) eps-greedy probabilities around deterministic ``actions``."""
    p = np.full((len(actions), n_actions), eps / n_actions)
    p[np.arange(len(actions)), actions] += 1.0 - eps
    return p


def ope_estimates(prep, cohort, policies: Mapping[str, Policy], *, split: str = "test", gamma: float = 0.99,
                  n_boot: int = 1000, seed: int = 0, fqe_steps: int = 5000) -> dict[str, dict]:
    """WIS, FQE and WDR estimates of each policy's expected discounted return from the start of a
    ``split`` episode, with bootstrap 95% intervals over episodes (the same resamples for all three).

    ``policies``: name -> fn(clinical, scaled_obs) -> int actions, a deterministic function of the
    state. WIS and WDR use it softened eps-greedy (eps = ``EPS``); FQE evaluates it as it is. FQE is
    fitted on the training split's transitions (never on the episodes it evaluates), with the
    step index t / H as an extra input, H the longest episode: the estimand is the return up to
    the end of the observation window, so Q depends on the time left. Its interval resamples the
    evaluated episodes' start values with the fitted Q held fixed: it leaves out the fitting error.
    """
    A = cohort.n_actions
    tr = prep.of(split)
    order = _sorted(tr)
    pi_b = behaviour_probs(prep, cohort, split)[order]
    obs, act, rew, stay, step = (np.asarray(getattr(tr, k))[order] for k in ("obs", "action", "reward", "stay_id", "step"))
    fit = prep.train
    fo = _sorted(fit)
    horizon = float(max(fit.step.max(), step.max()) + 1)
    fstay = fit.stay_id[fo]
    f_end = np.r_[fstay[1:] != fstay[:-1], True].astype(np.float32)
    x_fit = np.c_[fit.obs[fo], fit.step[fo] / horizon].astype(np.float32)
    x_eval = np.c_[obs, step / horizon].astype(np.float32)
    ep, _, starts = _episode_index(stay)
    n = len(starts)
    idx = np.random.default_rng(seed).integers(0, n, (n_boot, n)) if n_boot else None
    clinical = prep.featurizer.unscale(obs)
    unscale = prep.featurizer.unscale
    results: dict[str, dict] = {}
    for name, fn in progress(policies.items(), total=len(policies), desc="off-policy estimates", unit="policies"):
        actions = np.asarray(fn(clinical, obs), dtype=np.int64)
        probs = soft_probs(actions, A)
        pi_e = probs[np.arange(len(act)), act]
        out = wis_bootstrap(stay, rew, pi_e, pi_b, gamma, n_boot=n_boot, seed=seed) if n_boot else wis(stay, rew, pi_e, pi_b, gamma)
        G, logw = _per_episode(stay, rew, np.log(pi_e) - np.log(pi_b), gamma)
        matched = np.bincount(ep, weights=(actions != act).astype(float)) == 0
        res = {"wis": out["wis"], "wis_ci": out.get("ci"), **weight_diagnostics(logw, matched),
               "step_match_share": float(np.mean(actions == act)), "behaviour_return": float(G.mean())}

        def pol(x, fn=fn):
            z = x[:, :-1]
            return fn(unscale(z), z)

        t0 = time.perf_counter()
        fqe = fit_fqe(x_fit, fit.action[fo], fit.reward[fo], f_end, pol, n_actions=A, gamma=gamma,
                      steps=fqe_steps, seed=seed)
        Q = q_matrix(fqe, x_eval, A)
        res["fqe_fit_s"] = time.perf_counter() - t0
        v0 = Q[starts, actions[starts]]
        res["fqe"] = float(v0.mean())
        res["fqe_ci"] = _percentile_ci(v0[idx].mean(axis=1)) if n_boot else None
        dr = doubly_robust(stay, rew, pi_e, pi_b, Q[np.arange(len(act)), act], (probs * Q).sum(axis=1),
                           gamma=gamma, weighted=True, n_boot=n_boot, seed=seed)
        res["dr"], res["dr_ci"] = dr["dr"], dr.get("ci")
        res.update(n_episodes=n, eps=EPS, gamma=gamma, fqe_steps=fqe_steps, n_boot=n_boot)
        results[name] = res
    return results
