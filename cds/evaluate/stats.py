"""Statistics of the evaluation tables (paper Table 2), as small pure functions.

Every test is statsmodels'; this module only names the inputs and shapes the outputs:

- a difference of two proportions (policy vs reference): Newcombe's hybrid-score 95% CI
  (``confint_proportions_2indep``) and the pooled two-proportion z test (``proportions_ztest``);
- Cohen's d with the pooled standard deviation, from summary statistics (a 0/1 outcome has
  mean k/n and sample variance k(n-k)/(n(n-1)));
- a one-way ANOVA across policies (``anova_oneway``, equal variances: the classical F test);
- a correction of a family of p-values (``multipletests``, Holm by default).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.oneway import anova_oneway
from statsmodels.stats.proportion import confint_proportions_2indep, proportions_ztest

ERR_EMPTY = "{what}: needs at least one observation in each group, got n = {n1} and {n2}"
ERR_GROUPS = "anova: needs at least two groups with two or more observations each, got {sizes}"
ERR_COUNTS = "{what}: counts must satisfy 0 <= k <= n, got k = {k}, n = {n}"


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


def anova(groups: Mapping[str, np.ndarray]) -> dict:
    """Classical one-way ANOVA of the per-unit outcome across groups: F(df_num, df_denom), p."""
    sizes = {k: int(len(v)) for k, v in groups.items()}
    data = [np.asarray(v, float) for v in groups.values() if len(v) >= 2]
    if len(data) < 2:
        raise ValueError(ERR_GROUPS.format(sizes=sizes))
    res = anova_oneway(data, use_var="equal")
    return {"F": _finite(res.statistic), "df_num": float(res.df_num), "df_denom": float(res.df_denom),
            "p": _finite(res.pvalue), "groups": list(groups), "test": "one-way ANOVA (equal variances)"}


def adjust_pvalues(pvalues: Sequence[float | None], *, method: str = "holm", alpha: float = 0.05) -> list[float | None]:
    """p-values corrected for multiple comparisons (statsmodels ``multipletests``); None stays None."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    out: list[float | None] = [None] * len(pvalues)
    if idx:
        adj = multipletests([pvalues[i] for i in idx], alpha=alpha, method=method)[1]
        for i, p in zip(idx, adj):
            out[i] = float(p)
    return out


def compare_to_reference(counts: Mapping[str, tuple[int, int]], reference: str, *, method: str = "holm",
                         alpha: float = 0.05) -> dict[str, dict]:
    """Every policy's proportion against ``reference``'s: difference, CI, d, p and the p-value
    corrected over the family of comparisons (one per policy other than the reference)."""
    k2, n2 = counts[reference]
    rows = {name: proportion_difference(k, n, k2, n2, alpha=alpha)
            for name, (k, n) in counts.items() if name != reference}
    adj = adjust_pvalues([r["p"] for r in rows.values()], method=method, alpha=alpha)
    for r, p in zip(rows.values(), adj):
        r["p_adjusted"] = p
        r["significant"] = p is not None and p < alpha
    return rows


def binary_groups(counts: Mapping[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    """0/1 arrays with k ones out of n per group: the per-unit data behind a proportion."""
    out = {}
    for name, (k, n) in counts.items():
        a = np.zeros(n)
        a[:k] = 1.0
        out[name] = a
    return out
