"""Error control and power of the audit's verdicts: small pure functions.

Every finding (a policy's DP difference, EO difference or disparate impact, for one attribute
or intersection and one action class) is judged by two one-sided tests on its *excess* over
the tolerance, ``x = disparity − tolerance`` (for DI, the largest of ``log(0.8) − log DI_g``
and ``log DI_g − log(1.25)`` over the assessed groups ``g``, so ``x > 0`` exactly when a group
lies outside the four-fifths band):

* FAIL test, H0: ``x ≤ 0`` against ``x > 0``;
* PASS test, H0: ``x ≥ 0`` against ``x < 0``.

Both use the bootstrap: the estimate is bias-corrected, ``x̂ = 2·x − mean(x*)`` (a max − min
over groups is biased upwards), and ``z = x̂ / sd(x*)``; ``p_fail = 1 − Φ(z)``, ``p_pass = Φ(z)``.
The p-values of one policy's findings (every class, the per-action classes included, every
attribute and intersection, every metric) form one family per test, adjusted by Holm's
method (``statsmodels.stats.multitest.multipletests``), which controls the family-wise error
rate at ``alpha``. A finding FAILs when its adjusted ``p_fail < alpha``, PASSes when its
adjusted ``p_pass < alpha`` (and every group was assessed), and is INCONCLUSIVE otherwise.

The minimum detectable difference (MDD) is the smallest true disparity that the FAIL test
detects with 80 % power at the first Holm level ``alpha / m`` (``m`` the family size), for the
two smallest assessed groups: the effect size ``d`` of ``statsmodels.stats.power.NormalIndPower``
(one-sided, in closed form) for their effective sizes ``n1, n2`` (rows over the bootstrap
design effect), and

    DP, EO:  MDD = tolerance + d · sqrt(p̄ (1 − p̄))          (p̄ the two groups' mean rate)
    DI:      MDD = 0.8 · exp(−d · sqrt((1 − p_ref) / p_ref))   (the log ratio's unit variance)

which equals ``tolerance + (z_{1−α/m} + z_{0.8}) · sqrt(p̄(1 − p̄)(1/n1 + 1/n2))``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist

import numpy as np
from statsmodels.stats.multitest import multipletests

POWER = 0.8
METHOD = "holm"
MAX_NAN_FRAC = 0.05  # as percentile_ci: undefined when more resamples than this are undefined


def _sf(z: float) -> float:
    """1 − Φ(z), the standard normal upper tail."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def excess_tests(point: float, boot: np.ndarray) -> tuple[float | None, float | None, float | None, float | None]:
    """``(estimate, se, p_fail, p_pass)`` of an excess ``x`` (point value, resampled values);
    all None when the statistic is undefined."""
    b = np.asarray(boot, np.float64)
    ok = np.isfinite(b)
    if point is None or not math.isfinite(point) or ok.sum() < 2 or 1 - ok.mean() > MAX_NAN_FRAC:
        return None, None, None, None
    est = 2.0 * float(point) - float(b[ok].mean())
    se = float(b[ok].std(ddof=1))
    if se == 0:
        return est, 0.0, float(est <= 0), float(est >= 0)
    z = est / se
    return est, se, _sf(z), _sf(-z)


def holm(p_values: Sequence[float], *, alpha: float) -> tuple[list[bool], list[float]]:
    """Holm's step-down adjustment: (rejected, adjusted p-values)."""
    if not len(p_values):
        return [], []
    reject, p_adj, _, _ = multipletests(list(p_values), alpha=alpha, method=METHOD)
    return [bool(r) for r in reject], [float(p) for p in p_adj]


def effective_size(rate: float, rows: float, boot_rates: np.ndarray) -> float:
    """Rows over the design effect: ``p (1 − p) / var*(p)``, at most ``rows`` (clustering only shrinks it)."""
    b = np.asarray(boot_rates, np.float64)
    b = b[np.isfinite(b)]
    if b.size < 2 or not (0 < rate < 1):
        return float(rows)
    var = float(b.var(ddof=1))
    return float(rows) if var <= 0 else min(float(rows), rate * (1 - rate) / var)


def detectable_effect(n1: float, n2: float, *, alpha: float, power: float = POWER) -> float | None:
    """Cohen's d detected with ``power`` by a one-sided z-test at ``alpha`` with groups of n1, n2:
    ``(z_{1−alpha} + z_{power}) · sqrt(1/n1 + 1/n2)``, the closed form of
    ``statsmodels.stats.power.NormalIndPower().solve_power(nobs1=n1, ratio=n2/n1, alternative="larger")``
    (tests/fairness/test_power.py checks the two agree; the closed form avoids its root search)."""
    if not (n1 >= 1 and n2 >= 1):
        return None
    z = NormalDist()
    return (z.inv_cdf(1 - alpha) + z.inv_cdf(power)) * math.sqrt(1 / n1 + 1 / n2)


def mdd_difference(*, tolerance: float, n1: float, n2: float, p1: float, p2: float, alpha: float,
                   power: float = POWER) -> float | None:
    """The smallest rate difference (DP or EO) detected above ``tolerance`` with ``power``."""
    d = detectable_effect(n1, n2, alpha=alpha, power=power)
    pbar = (p1 + p2) / 2
    if d is None or not (0 < pbar < 1):
        return None
    return tolerance + d * math.sqrt(pbar * (1 - pbar))


def mdd_ratio(*, low: float, n_group: float, n_ref: float, p_ref: float, alpha: float,
              power: float = POWER) -> float | None:
    """The largest DI below ``low`` that could still go undetected: ``low · exp(−d · σ)``,
    ``σ² = (1 − p_ref) / p_ref`` the unit variance of a log rate."""
    d = detectable_effect(n_group, n_ref, alpha=alpha, power=power)
    if d is None or not (0 < p_ref < 1):
        return None
    return low * math.exp(-d * math.sqrt((1 - p_ref) / p_ref))
