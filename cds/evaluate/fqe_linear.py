"""Fitted Q evaluation in closed form on precomputed target actions, refitted on patient resamples.

Q is linear in per-action features, Q(s, a) = theta_a . x(s), with x(s) = [1, z, tau, tau^2]
(z the scaled observation, tau = t / H the step over the longest episode: the estimand is the
return up to the end of the observation window, so Q depends on the time left). Its fixed point
on the logged rows (LSTD-Q, Lagoudakis & Parr 2003, the limit of fitted Q iteration with this
linear class) solves

    sum_i c_i phi_i (phi_i - gamma (1 - end_i) phi'_i)^T theta + lambda theta = sum_i c_i phi_i r_i,

phi_i = e_{a_i} (x) x(s_i) and phi'_i = sum_a pi(a | s'_i) e_a (x) x(s'_i): the evaluated policy's
action distribution on the next states is computed once, before the fit (``target_next``), never
per minibatch. ``end_i`` = 1 on an episode's last row (death, discharge or the horizon).

The row weights c_i are the number of times a row's patient is drawn, so one solve per bootstrap
resample of patients refits Q (Efron's bootstrap of the whole fit): the interval carries the error
of the fit, not just the spread of the start states. Every resample costs one (A d)-sized solve;
the sufficient statistics that do not depend on the policy are shared.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_RIDGE = 1.0
DEFAULT_RIDGE_SHARED = 1e-3
# the action-specific penalty of ope_estimates, relative to the rows per action (n / A): chosen on the
# calibration benchmark (benchmarks/bench_ope.py; 0.7 = 3000 on synth_8000's 63,880 training rows)
DEFAULT_SHRINK = 0.7
ERR_SHAPES = "fqe_linear: {name} has {got} rows, expected {n}"
ERR_UNENDED = "fqe_linear: the last row must end an episode (end[-1] == 1)"
_CHUNK = 8192


def state_features(obs: np.ndarray, step: np.ndarray, horizon: float) -> np.ndarray:
    """x(s) = [1, z, tau, tau^2] with tau = step / horizon (float64)."""
    tau = np.asarray(step, float)[:, None] / float(horizon)
    z = np.asarray(obs, float)
    return np.hstack([np.ones((len(z), 1)), z, tau, tau**2])


@dataclass(frozen=True)
class FqeData:
    """Logged rows for the fit: features, logged action, reward, continuation 1 - end, next features."""

    x: np.ndarray  # (n, d)
    action: np.ndarray  # (n,)
    reward: np.ndarray  # (n,)
    cont: np.ndarray  # (n,) 0 on the last row of an episode
    x_next: np.ndarray  # (n, d); rows with cont = 0 are never read
    n_actions: int

    def __post_init__(self):
        n = len(self.x)
        for name in ("action", "reward", "cont", "x_next"):
            got = len(getattr(self, name))
            if got != n:
                raise ValueError(ERR_SHAPES.format(name=name, got=got, n=n))
        if n and self.cont[-1] != 0:
            raise ValueError(ERR_UNENDED)


def _weighted_outer(w: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(B, d, e) = sum_i w[b, i] x_i y_i^T, in row chunks."""
    B, d, e = w.shape[0], x.shape[1], y.shape[1]
    out = np.zeros((B, d * e))
    for s in range(0, len(x), _CHUNK):
        xs, ys = x[s:s + _CHUNK], y[s:s + _CHUNK]
        out += w[:, s:s + _CHUNK] @ (xs[:, :, None] * ys[:, None, :]).reshape(len(xs), d * e)
    return out.reshape(B, d, e)


@dataclass(frozen=True)
class FqeStats:
    """The policy-free sufficient statistics: per-action sum c x x^T and sum c r x, per resample."""

    diag: np.ndarray  # (B, A, d, d)
    rhs: np.ndarray  # (B, A, d)


def policy_free_stats(data: FqeData, weights: np.ndarray) -> FqeStats:
    """``weights`` (B, n): row weights of each resample (row 0 is usually all ones)."""
    A, d = data.n_actions, data.x.shape[1]
    B = weights.shape[0]
    diag, rhs = np.zeros((B, A, d, d)), np.zeros((B, A, d))
    for a in range(A):
        m = data.action == a
        if not m.any():
            continue
        diag[:, a] = _weighted_outer(weights[:, m], data.x[m], data.x[m])
        rhs[:, a] = weights[:, m] @ (data.reward[m, None] * data.x[m])
    return FqeStats(diag, rhs)


def fit(data: FqeData, target_next: np.ndarray, *, gamma: float, weights: np.ndarray | None = None,
        stats: FqeStats | None = None, ridge: float = DEFAULT_RIDGE, shared: bool = True,
        ridge_shared: float = DEFAULT_RIDGE_SHARED) -> np.ndarray:
    """theta (B, A, d) of the LSTD-Q fixed point for each row-weight vector in ``weights`` (B, n).

    ``target_next`` (n, A): pi(a | s'_i), the evaluated policy on each row's next state (any
    distribution; rows with cont = 0 are ignored). With ``shared``, theta_a = theta_0 + delta_a:
    a part common to all actions (penalty ``ridge_shared``) plus an action's own (penalty
    ``ridge``), so that an action seldom logged in a region is shrunk towards the value of the
    logged actions there, not towards 0.
    """
    n, A, d = len(data.x), data.n_actions, data.x.shape[1]
    if weights is None:
        weights = np.ones((1, n))
    if len(target_next) != n:
        raise ValueError(ERR_SHAPES.format(name="target_next", got=len(target_next), n=n))
    stats = stats if stats is not None else policy_free_stats(data, weights)
    p = np.asarray(target_next, float) * (gamma * data.cont)[:, None]
    rows, nxt = np.nonzero(p)
    groups = []  # (logged action, next action, rows, next features weighted by gamma (1 - end) pi)
    for a in range(A):
        in_a = data.action[rows] == a
        for b_act in np.unique(nxt[in_a]):
            r = rows[in_a & (nxt == b_act)]
            groups.append((a, int(b_act), r, data.x_next[r] * p[r, b_act][:, None]))
    B = weights.shape[0]
    M = np.zeros((B, A, d, A, d))
    for a in range(A):
        M[:, a, :, a, :] = stats.diag[:, a]
    for a, b_act, r, wy in groups:
        M[:, a, :, b_act, :] -= _weighted_outer(weights[:, r], data.x[r], wy)
    rhs = stats.rhs
    pen = np.full((A, d), float(ridge))
    if shared:  # slot 0: theta_0, seen by every row; slots 1..A: delta_a
        Mx = np.zeros((B, A + 1, d, A + 1, d))
        Mx[:, 1:, :, 1:, :] = M
        Mx[:, 0, :, 1:, :] = M.sum(axis=1)
        Mx[:, 1:, :, 0, :] = M.sum(axis=3)
        Mx[:, 0, :, 0, :] = M.sum(axis=(1, 3))
        M, A1 = Mx, A + 1
        rhs = np.concatenate([rhs.sum(axis=1, keepdims=True), rhs], axis=1)
        pen = np.vstack([np.full((1, d), float(ridge_shared)), pen])
    else:
        A1 = A
    M = M.reshape(B, A1 * d, A1 * d)
    M += np.diag(pen.ravel())
    theta = np.linalg.solve(M, rhs.reshape(B, A1 * d, 1))[..., 0].reshape(B, A1, d)
    return theta[:, :1] + theta[:, 1:] if shared else theta


def q_values(theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(B, N, A) Q_b(s, a) = theta_b[a] . x(s)."""
    return np.einsum("bad,nd->bna", theta, x)


def patient_weights(patient: np.ndarray, n_boot: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Row weights (1 + n_boot, n): row 0 all ones, then the multiplicity of each row's patient in
    a resample of the patients with replacement; also the (n_boot, n_patients) patient counts."""
    _, inv = np.unique(patient, return_inverse=True)
    k = int(inv.max()) + 1 if len(inv) else 0
    counts = rng.multinomial(k, np.full(k, 1.0 / k), size=n_boot).astype(float) if n_boot else np.zeros((0, k))
    return np.vstack([np.ones(len(inv)), counts[:, inv]]), counts
