"""The stay-level bootstrap, vectorised: every count the audit needs, per group, per resample.

Rows within a stay are correlated (one patient, consecutive 4-hour blocks), so the
resampling unit is the stay: each of ``B`` resamples draws ``S`` stays with
replacement (a multinomial count per stay), and every row of a drawn stay enters
with that weight. One weight matrix ``W`` (B x S) serves all attributes, classes
and policies, so the model's and the clinicians' metrics are *paired*: their
difference has its own bootstrap distribution.

For one grouping of the rows (an attribute or an intersection), the rows of one
stay inside one group form a *unit*; per unit we sum a matrix of row indicators
``V`` (rows x M: 1, and per class the label and each policy's selection and true
positive). A group's resampled totals are then ``W[:, stay_of_unit] @ K_units``,
a matrix product of B x U_g by U_g x M.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix


def stay_weights(n_stays: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, n_stays) float32 resample counts: each row sums to ``n_stays``. Stored stay-major
    (the transpose of a C-ordered (n_stays, n_boot) array), so that a group's stays are contiguous
    rows of ``W.T`` (:func:`group_totals`).

    Row ``b`` counts ``n_stays`` uniform draws of a stay with replacement (a multinomial with
    equal probabilities), drawn in chunks of rows so that memory stays bounded.
    """
    rng = np.random.default_rng(seed)
    W = np.zeros((n_stays, n_boot), np.float32).T
    if n_stays == 0 or n_boot == 0:
        return W
    chunk = max(1, 4_000_000 // n_stays)
    for b0 in range(0, n_boot, chunk):
        b1 = min(n_boot, b0 + chunk)
        draws = rng.integers(0, n_stays, size=(b1 - b0, n_stays)) + (np.arange(b1 - b0) * n_stays)[:, None]
        W[b0:b1] = np.bincount(draws.ravel(), minlength=(b1 - b0) * n_stays).reshape(b1 - b0, n_stays)
    return W


def sum_by(index: np.ndarray, X: np.ndarray, n: int) -> np.ndarray:
    """``out[k] = X[index == k].sum(axis=0)`` for k in 0..n-1 (a sparse indicator matrix product)."""
    ind = csr_matrix((np.ones(len(index)), (np.asarray(index, np.int64), np.arange(len(index)))), shape=(n, len(index)))
    return np.asarray(ind @ X)


def group_totals(stay_idx: np.ndarray, group_code: np.ndarray, n_groups: int, V: np.ndarray,
                 W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sum ``V`` (rows x M) per group, on the data and under each stay resample ``W`` (B x S).

    Returns ``rows (G,), stays (G,), unit_any (G, M), point (G, M), boot (B, G, M)``.
    """
    m = V.shape[1]
    key = stay_idx.astype(np.int64) * n_groups + group_code.astype(np.int64)
    units, unit_of_row = np.unique(key, return_inverse=True)
    unit_stay = (units // n_groups).astype(np.int64)
    unit_group = (units % n_groups).astype(np.int64)
    K = sum_by(unit_of_row, V.astype(np.float64), len(units))
    rows = np.bincount(group_code, minlength=n_groups).astype(np.int64)
    stays = np.bincount(unit_group, minlength=n_groups).astype(np.int64)
    point = sum_by(unit_group, K, n_groups)
    unit_any = np.rint(sum_by(unit_group, (K > 0).astype(np.float64), n_groups)).astype(np.int64)
    B = W.shape[0]
    boot = np.zeros((B, n_groups, m), np.float64)
    K32 = K.astype(np.float32)
    Wt = W.T if W.T.flags.c_contiguous else None  # (stays x B): a group's stays are whole rows of it
    for g in range(n_groups):
        sel = np.flatnonzero(unit_group == g)
        if sel.size:
            boot[:, g, :] = (K32[sel].T @ Wt[unit_stay[sel]]).T if Wt is not None else W[:, unit_stay[sel]] @ K32[sel]
    return rows, stays, unit_any, point, boot


def percentile_ci(samples: np.ndarray, level: float = 0.95, *, axis: int = 0, max_nan_frac: float = 0.05):
    """Percentile CI over ``axis`` (linear interpolation, NaNs ignored), vectorised.

    Undefined (NaN) where more than ``max_nan_frac`` of the resamples are undefined
    (e.g. a group absent from many resamples). Returns two floats for a 1-D input,
    else two arrays of the remaining shape.
    """
    x = np.moveaxis(np.asarray(samples, np.float64), axis, 0)
    B, rest = x.shape[0], x.shape[1:]
    x = x.reshape(B, -1)
    a = (1.0 - level) / 2.0
    valid = ~np.isnan(x)
    n = valid.sum(axis=0)
    xs = np.sort(x, axis=0)  # NaN sorts last
    out = []
    for q in (a, 1.0 - a):
        pos = q * np.maximum(n - 1, 0)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, np.maximum(n - 1, 0))
        frac = pos - lo
        v_lo = np.take_along_axis(xs, lo[None], axis=0)[0]
        v_hi = np.take_along_axis(xs, hi[None], axis=0)[0]
        with np.errstate(invalid="ignore"):
            v = np.where(frac > 0, v_lo + (v_hi - v_lo) * frac, v_lo)
        v = np.where((n == 0) | (1 - n / B > max_nan_frac), np.nan, v)
        out.append(v.reshape(rest))
    lo, hi = out
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi
