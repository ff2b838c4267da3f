"""The evaluation statistics against statsmodels called directly, and Cohen's d by hand."""

import math

import numpy as np
import pytest
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.oneway import anova_oneway
from statsmodels.stats.proportion import confint_proportions_2indep, proportions_ztest

from cds.evaluate import stats


def test_cohens_d_by_hand():
    x, y = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0]
    # means 2.5 and 4; sample variances 5/3 and 4; pooled (3 * 5/3 + 2 * 4) / 5 = 13/5
    assert stats.cohens_d(x, y) == pytest.approx((2.5 - 4.0) / math.sqrt(13 / 5))
    assert stats.cohens_d(y, x) == pytest.approx(-stats.cohens_d(x, y))
    assert stats.cohens_d([1.0, 1.0], [1.0, 1.0]) is None  # no spread: undefined


def test_cohens_d_binary_matches_the_samples():
    k1, n1, k2, n2 = 7, 10, 3, 12
    x = np.r_[np.ones(k1), np.zeros(n1 - k1)]
    y = np.r_[np.ones(k2), np.zeros(n2 - k2)]
    assert stats.cohens_d_binary(k1, n1, k2, n2) == pytest.approx(stats.cohens_d(x, y))
    # by hand: p1 = 0.7, s1^2 = 7*3/(10*9); p2 = 0.25, s2^2 = 3*9/(12*11)
    sp = math.sqrt((9 * 21 / 90 + 11 * 27 / 132) / 20)
    assert stats.cohens_d_binary(k1, n1, k2, n2) == pytest.approx((0.7 - 0.25) / sp)


def test_proportion_difference_is_statsmodels():
    k1, n1, k2, n2 = 530, 1000, 470, 1000
    r = stats.proportion_difference(k1, n1, k2, n2)
    lo, hi = confint_proportions_2indep(k1, n1, k2, n2, method="newcomb", compare="diff")
    z, p = proportions_ztest([k1, k2], [n1, n2])
    assert r["delta"] == pytest.approx(0.06)
    assert r["ci"] == pytest.approx([lo, hi])
    assert r["z"] == pytest.approx(z) and r["p"] == pytest.approx(p)
    assert r["ci"][0] < r["delta"] < r["ci"][1]
    assert r["d"] == pytest.approx(stats.cohens_d_binary(k1, n1, k2, n2))


def test_proportion_difference_constant_groups():
    r = stats.proportion_difference(10, 10, 20, 20)  # both all ones: no difference, p = 1
    assert r["delta"] == 0 and r["p"] == 1.0 and r["d"] is None
    with pytest.raises(ValueError, match="0 <= k <= n"):
        stats.proportion_difference(11, 10, 1, 10)


def test_anova_is_statsmodels():
    rng = np.random.default_rng(0)
    groups = {"a": rng.normal(0, 1, 50), "b": rng.normal(0.5, 1, 60), "c": rng.normal(0.2, 1, 40)}
    r = stats.anova(groups)
    ref = anova_oneway(list(groups.values()), use_var="equal")
    assert r["F"] == pytest.approx(ref.statistic) and r["p"] == pytest.approx(ref.pvalue)
    assert (r["df_num"], r["df_denom"]) == (2, 147)
    # the classical F by hand
    allx = np.concatenate(list(groups.values()))
    ssb = sum(len(g) * (g.mean() - allx.mean()) ** 2 for g in groups.values())
    ssw = sum(((g - g.mean()) ** 2).sum() for g in groups.values())
    assert r["F"] == pytest.approx((ssb / 2) / (ssw / 147))
    with pytest.raises(ValueError, match="at least two groups"):
        stats.anova({"a": np.ones(5)})


def test_adjust_pvalues_is_multipletests_and_keeps_none():
    p = [0.01, None, 0.04, 0.03]
    got = stats.adjust_pvalues(p)
    ref = multipletests([0.01, 0.04, 0.03], method="holm")[1]
    assert got[1] is None
    assert [got[0], got[2], got[3]] == pytest.approx(list(ref))
    assert stats.adjust_pvalues(p, method="bonferroni")[0] == pytest.approx(0.03)


def test_compare_to_reference():
    counts = {"ref": (50, 100), "a": (70, 100), "b": (52, 100)}
    rows = stats.compare_to_reference(counts, "ref")
    assert set(rows) == {"a", "b"}
    raw = [proportions_ztest([70, 50], [100, 100])[1], proportions_ztest([52, 50], [100, 100])[1]]
    adj = multipletests(raw, method="holm")[1]
    assert rows["a"]["p_adjusted"] == pytest.approx(adj[0]) and rows["b"]["p_adjusted"] == pytest.approx(adj[1])
    assert rows["a"]["significant"] and not rows["b"]["significant"]
    g = stats.binary_groups(counts)
    assert g["a"].sum() == 70 and len(g["a"]) == 100
