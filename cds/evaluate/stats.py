"""Statistics of the evaluation tables (paper Table 2), as small pure functions.

Comparisons across policies (``cds evaluate``) are **patient-clustered and paired**: every
policy is rolled out from the same resampled admissions, so episode ``i`` of every policy
belongs to the same patient. :func:`paired_cluster_bootstrap` resamples *patients* (with
all their episodes, and all policies together), and a metric is the ratio of its totals
over the resampled patients (the pooled proportion for TCR/survival, the share of blocks
for SS/ER, the mean return for value). n is the number of patients. The per-patient totals
come from :func:`cluster_totals`; Cohen's h (:func:`cohens_h`) sizes a difference of two
proportions. There is no omnibus test: a classical ANOVA over episodes or actions would
ignore the clustering.

The independent-sample helpers below (statsmodels' tests) remain for two-sample questions
where the units really are independent:

- a difference of two proportions (policy vs reference): Newcombe's hybrid-score 95% CI
  (``confint_proportions_2indep``) and the pooled two-proportion z test (``proportions_ztest``);
- Cohen's d with the pooled standard deviation, from summary statistics (a 0/1 outcome has
  mean k/n and sample variance k(n-k)/(n(n-1)));
- a correction of a family of p-values (``multipletests``, Holm by default).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.proportion import confint_proportions_2indep, proportions_ztest

ERR_EMPTY = "{what}: needs at least one observation in each group, got n = {n1} and {n2}"
ERR_COUNTS = "{what}: counts must satisfy 0 <= k <= n, got k = {k}, n = {n}"
ERR_CLUSTER_SHAPE = "{what}: numerator, denominator and cluster must have one entry per episode, got {shapes}"
ERR_CLUSTER_RANGE = "{what}: cluster ids must be integers in 0..{hi}, got {lo_seen}..{hi_seen}"
ERR_POLICIES = "paired_cluster_bootstrap: every policy needs totals over the same {n} patients; {name!r} has {got}"
ERR_REFERENCE = "paired_cluster_bootstrap: reference {name!r} is not one of {choices}"
ERR_PROPORTION = "cohens_h: proportions must be in [0, 1], got {p1!r} and {p2!r}"


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def cohens_d_summary(mean1: float, var1: float, n1: int, mean2: float, var2: float, n2: int) -> float | None:
    """(mean1 - mean2) / s_p with s_p^2 = ((n1-1) var1 + (n2-1) var2) / (n1 + n2 - 2);
    ``var`` are sample variances (ddof = 1). None when s_p is 0 or undefined."""
    if n1 < 1 or n2 < 1:
        raise ValueError(ERR_EMPTY.format(what="cohens_d", n1=n1, n2=n2))
    if n1 + n2 <= 2:
        return None
    sp2 = ((n1 - 1) * var1 + (n2 - 1) * var2) / (n1 + n2 - 2)
    if not sp2 > 0:
        return None
    return _finite((mean1 - mean2) / math.sqrt(sp2))


def cohens_d(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Cohen's d of two samples (pooled standard deviation)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    vx = float(x.var(ddof=1)) if len(x) > 1 else 0.0
    vy = float(y.var(ddof=1)) if len(y) > 1 else 0.0
    return cohens_d_summary(float(x.mean()) if len(x) else 0.0, vx, len(x),
                            float(y.mean()) if len(y) else 0.0, vy, len(y))


def _binary_var(k: int, n: int) -> float:
    return k * (n - k) / (n * (n - 1)) if n > 1 else 0.0


def cohens_d_binary(k1: int, n1: int, k2: int, n2: int) -> float | None:
    """Cohen's d of two 0/1 samples given as counts (k successes out of n)."""
    _check_counts("cohens_d_binary", k1, n1)
    _check_counts("cohens_d_binary", k2, n2)
    return cohens_d_summary(k1 / n1, _binary_var(k1, n1), n1, k2 / n2, _binary_var(k2, n2), n2)


def _check_counts(what: str, k: int, n: int) -> None:
    if n < 1:
        raise ValueError(ERR_EMPTY.format(what=what, n1=n, n2="?"))
    if not 0 <= k <= n:
        raise ValueError(ERR_COUNTS.format(what=what, k=k, n=n))


def proportion_difference(k1: int, n1: int, k2: int, n2: int, *, alpha: float = 0.05) -> dict:
    """p1 - p2 with its (1 - alpha) CI (Newcombe), the z test's statistic and two-sided p,
    and Cohen's d. Group 1 is the evaluated policy, group 2 the reference."""
    _check_counts("proportion_difference", k1, n1)
    _check_counts("proportion_difference", k2, n2)
    lo, hi = confint_proportions_2indep(k1, n1, k2, n2, method="newcomb", compare="diff", alpha=alpha)
    if (k1 + k2) in (0, n1 + n2):  # both samples constant and equal: no evidence of a difference
        z, p = 0.0, 1.0
    else:
        z, p = proportions_ztest([k1, k2], [n1, n2], alternative="two-sided")
    return {"delta": k1 / n1 - k2 / n2, "ci": [_finite(lo), _finite(hi)], "z": _finite(z), "p": _finite(p),
            "d": cohens_d_binary(k1, n1, k2, n2), "n": [int(n1), int(n2)]}


def adjust_pvalues(pvalues: Sequence[float | None], *, method: str = "holm", alpha: float = 0.05) -> list[float | None]:
    """p-values corrected for multiple comparisons (statsmodels ``multipletests``); None stays None."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    out: list[float | None] = [None] * len(pvalues)
    if idx:
        adj = multipletests([pvalues[i] for i in idx], alpha=alpha, method=method)[1]
        for i, p in zip(idx, adj):
            out[i] = float(p)
    return out


def cohens_h(p1: float, p2: float) -> float:
    """Cohen's h = 2 asin(sqrt(p1)) - 2 asin(sqrt(p2)), the effect size of two proportions
    (0.2 small, 0.5 medium, 0.8 large; Cohen 1988, §6.2)."""
    if not (0.0 <= p1 <= 1.0 and 0.0 <= p2 <= 1.0):
        raise ValueError(ERR_PROPORTION.format(p1=p1, p2=p2))
    return 2.0 * math.asin(math.sqrt(p1)) - 2.0 * math.asin(math.sqrt(p2))


def cluster_totals(numerator, denominator, cluster, n_clusters: int, *,
                   what: str = "cluster_totals") -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums (n_clusters,) of a per-episode numerator and denominator.

    An episode-level proportion has numerator 0/1 and denominator 1; a block-level share
    (SS, ER) has the episode's count of qualifying blocks over its blocks in the ICU; a mean
    return has the return over 1."""
    num, den = np.asarray(numerator, float), np.asarray(denominator, float)
    cl = np.asarray(cluster)
    if not (num.ndim == den.ndim == cl.ndim == 1 and len(num) == len(den) == len(cl)):
        raise ValueError(ERR_CLUSTER_SHAPE.format(what=what, shapes=[num.shape, den.shape, cl.shape]))
    if len(cl) and (not np.issubdtype(cl.dtype, np.integer) or cl.min() < 0 or cl.max() >= n_clusters):
        raise ValueError(ERR_CLUSTER_RANGE.format(what=what, hi=n_clusters - 1, lo_seen=cl.min(), hi_seen=cl.max()))
    return (np.bincount(cl, weights=num, minlength=n_clusters),
            np.bincount(cl, weights=den, minlength=n_clusters))


def cluster_bootstrap_weights(n_clusters: int, *, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, n_clusters) multiplicities: row b counts how often each patient was drawn when
    ``n_clusters`` patients are resampled with replacement (one shared draw for every policy)."""
    rng = np.random.default_rng(seed)
    w = np.empty((n_boot, n_clusters))
    for b in range(n_boot):
        w[b] = np.bincount(rng.integers(0, n_clusters, n_clusters), minlength=n_clusters)
    return w


def _ratio(w: np.ndarray, num: np.ndarray, den: np.ndarray) -> np.ndarray:
    d = w @ den
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(d > 0, (w @ num) / np.where(d > 0, d, 1.0), np.nan)


def bootstrap_p(deltas: np.ndarray) -> float:
    """Two-sided bootstrap p of H0: delta = 0, ``min(1, 2 min(P*(d <= 0), P*(d >= 0)))`` with the
    (1 + count) / (1 + B) correction; 1 when every replicate is exactly 0."""
    d = deltas[np.isfinite(deltas)]
    if not len(d) or np.all(d == 0):
        return 1.0
    b = len(d)
    lo, hi = (1 + np.sum(d <= 0)) / (b + 1), (1 + np.sum(d >= 0)) / (b + 1)
    return float(min(1.0, 2.0 * min(lo, hi)))


def _percentile_ci(x: np.ndarray, alpha: float) -> list[float | None]:
    x = x[np.isfinite(x)]
    if not len(x):
        return [None, None]
    return [float(np.percentile(x, 100 * alpha / 2)), float(np.percentile(x, 100 * (1 - alpha / 2)))]


def paired_cluster_bootstrap(totals: Mapping[str, tuple[np.ndarray, np.ndarray]], *, reference: str | None = None,
                             weights: np.ndarray | None = None, n_boot: int = 1000, seed: int = 0,
                             alpha: float = 0.05, proportion: bool = True, method: str = "holm") -> dict:
    """Values and differences of a metric across policies, by a paired patient bootstrap.

    ``totals[name] = (num, den)``: per-patient sums from :func:`cluster_totals`, over the same
    patients (index c is the same patient for every policy). Each replicate reweights the
    patients by one row of ``weights`` (:func:`cluster_bootstrap_weights`; pass the same
    matrix to several metrics to share the draw) and recomputes sum(num) / sum(den) for every
    policy, so a difference is paired within each replicate. Returns, per policy, the value
    and its percentile CI; against ``reference``, the difference, its CI, the bootstrap p
    (:func:`bootstrap_p`) Holm-adjusted over the policies, and Cohen's h when ``proportion``.
    """
    names = list(totals)
    n = len(next(iter(totals.values()))[0]) if names else 0
    for name, (num, den) in totals.items():
        if len(num) != n or len(den) != n:
            raise ValueError(ERR_POLICIES.format(n=n, name=name, got=(len(num), len(den))))
    if reference is not None and reference not in totals:
        raise ValueError(ERR_REFERENCE.format(name=reference, choices=", ".join(names)))
    w = cluster_bootstrap_weights(n, n_boot=n_boot, seed=seed) if weights is None else np.asarray(weights, float)
    point, reps = {}, {}
    for name, (num, den) in totals.items():
        num, den = np.asarray(num, float), np.asarray(den, float)
        point[name] = float(num.sum() / den.sum()) if den.sum() > 0 else None
        reps[name] = _ratio(w, num, den)
    out = {"n_patients": int(n), "n_boot": int(len(w)), "alpha": alpha, "reference": reference,
           "policies": {k: {"value": point[k], "ci": _percentile_ci(reps[k], alpha)} for k in names}, "rows": {}}
    if reference is None:
        return out
    rows = {}
    for name in names:
        if name == reference:
            continue
        d = reps[name] - reps[reference]
        v, r = point[name], point[reference]
        row = {"delta": None if v is None or r is None else v - r, "ci": _percentile_ci(d, alpha),
               "p": bootstrap_p(d), "n_patients": int(n)}
        if proportion:
            row["h"] = None if v is None or r is None else cohens_h(min(1.0, max(0.0, v)), min(1.0, max(0.0, r)))
        rows[name] = row
    adj = adjust_pvalues([r["p"] for r in rows.values()], method=method, alpha=alpha)
    for r, p in zip(rows.values(), adj):
        r["p_adjusted"] = p
        r["significant"] = p is not None and p < alpha
    out["rows"] = rows
    out["correction"] = method
    return out
