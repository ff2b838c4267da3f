"""The evaluation statistics against statsmodels called directly, Cohen's d and h by hand, and the
paired patient bootstrap against explicit resampling and statsmodels' cluster-robust standard errors."""

import math

import numpy as np
import pytest
from statsmodels.stats.multitest import multipletests
import statsmodels.api as sm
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


def test_adjust_pvalues_is_multipletests_and_keeps_none():
    p = [0.01, None, 0.04, 0.03]
    got = stats.adjust_pvalues(p)
    ref = multipletests([0.01, 0.04, 0.03], method="holm")[1]
    assert got[1] is None
    assert [got[0], got[2], got[3]] == pytest.approx(list(ref))
    assert stats.adjust_pvalues(p, method="bonferroni")[0] == pytest.approx(0.03)


def test_cohens_h_by_hand():
    # 2 asin(sqrt(.5)) - 2 asin(sqrt(.25)) = pi/2 - pi/3 = pi/6
    assert stats.cohens_h(0.5, 0.25) == pytest.approx(math.pi / 6)
    assert stats.cohens_h(1.0, 0.0) == pytest.approx(math.pi)
    assert stats.cohens_h(0.3, 0.3) == 0.0
    with pytest.raises(ValueError) as e:
        stats.cohens_h(1.2, 0.5)
    assert str(e.value) == "cohens_h: proportions must be in [0, 1], got 1.2 and 0.5"


def test_cluster_totals_by_hand_and_errors():
    num, den = stats.cluster_totals([1, 0, 1, 1], [1, 1, 1, 1], np.array([0, 0, 2, 2]), 3)
    assert num.tolist() == [1, 0, 2] and den.tolist() == [2, 0, 2]
    with pytest.raises(ValueError) as e:
        stats.cluster_totals([1, 0], [1, 1], np.array([0, 3]), 3)
    assert str(e.value) == "cluster_totals: cluster ids must be integers in 0..2, got 0..3"
    with pytest.raises(ValueError, match="one entry per episode"):
        stats.cluster_totals([1, 0], [1], np.array([0, 1]), 2)


def _clustered_data(n_patients=300, seed=0):
    """Episodes of patients with a patient effect; two policies on the same episodes."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 30, n_patients)
    pid = np.repeat(np.arange(n_patients), sizes)
    frailty = rng.normal(0, 1.2, n_patients)[pid]
    a = (rng.random(len(pid)) < 1 / (1 + np.exp(-(0.3 + frailty)))).astype(float)
    b = (rng.random(len(pid)) < 1 / (1 + np.exp(-(0.1 + frailty)))).astype(float)
    return pid, a, b


def test_bootstrap_resamples_patients_with_all_their_episodes():
    pid, a, b = _clustered_data(n_patients=40)
    n = 40
    tot = {"a": stats.cluster_totals(a, np.ones_like(a), pid, n), "b": stats.cluster_totals(b, np.ones_like(b), pid, n)}
    res = stats.paired_cluster_bootstrap(tot, reference="b", n_boot=50, seed=3)
    # the same replicates by explicit resampling: draw patients, concatenate all their episodes
    rng = np.random.default_rng(3)
    deltas = []
    for _ in range(50):
        drawn = rng.integers(0, n, n)
        rows = np.concatenate([np.flatnonzero(pid == c) for c in drawn])
        deltas.append(a[rows].mean() - b[rows].mean())
    lo, hi = np.percentile(deltas, [2.5, 97.5])
    assert res["rows"]["a"]["ci"] == pytest.approx([lo, hi])
    assert res["rows"]["a"]["delta"] == pytest.approx(a.mean() - b.mean())
    assert res["policies"]["a"]["value"] == pytest.approx(a.mean()) and res["n_patients"] == n
    assert res["rows"]["a"]["h"] == pytest.approx(stats.cohens_h(a.mean(), b.mean()))


def test_paired_bootstrap_se_matches_statsmodels_cluster_robust_se():
    pid, a, b = _clustered_data(n_patients=300)
    n = 300
    tot = {"a": stats.cluster_totals(a, np.ones_like(a), pid, n), "b": stats.cluster_totals(b, np.ones_like(b), pid, n)}
    w = stats.cluster_bootstrap_weights(n, n_boot=3000, seed=1)
    ra, rb = ((w @ tot[k][0]) / (w @ tot[k][1]) for k in ("a", "b"))
    boot_se = float(np.std(ra - rb, ddof=1))
    ols = sm.OLS(a - b, np.ones((len(a), 1))).fit(cov_type="cluster", cov_kwds={"groups": pid})
    assert boot_se == pytest.approx(float(ols.bse[0]), rel=0.08)
    # one policy's value: ignoring the clustering understates its uncertainty (patient effect,
    # ~15 episodes each); the patient bootstrap agrees with the cluster-robust SE
    se_a = float(np.std(ra, ddof=1))
    ols_a = sm.OLS(a, np.ones((len(a), 1))).fit(cov_type="cluster", cov_kwds={"groups": pid})
    assert se_a == pytest.approx(float(ols_a.bse[0]), rel=0.08)
    assert float(sm.OLS(a, np.ones((len(a), 1))).fit().bse[0]) < 0.7 * se_a
    # unpaired (independent) resampling of the two policies is wider than the paired one
    w2 = stats.cluster_bootstrap_weights(n, n_boot=3000, seed=2)
    unpaired = (w @ tot["a"][0]) / (w @ tot["a"][1]) - (w2 @ tot["b"][0]) / (w2 @ tot["b"][1])
    assert boot_se < 0.8 * float(np.std(unpaired, ddof=1))


def test_bootstrap_p_and_identical_policies():
    assert stats.bootstrap_p(np.zeros(10)) == 1.0
    # all 9 replicates > 0: P(d <= 0) = 1/10, P(d >= 0) = 10/10 -> p = 0.2
    assert stats.bootstrap_p(np.arange(1, 10, dtype=float)) == pytest.approx(0.2)
    pid, a, _ = _clustered_data(n_patients=30)
    tot = {"x": stats.cluster_totals(a, np.ones_like(a), pid, 30), "y": stats.cluster_totals(a, np.ones_like(a), pid, 30)}
    r = stats.paired_cluster_bootstrap(tot, reference="y", n_boot=100, seed=0)["rows"]["x"]
    assert r["delta"] == 0 and r["ci"] == [0, 0] and r["p"] == 1.0 and not r["significant"]
    with pytest.raises(ValueError) as e:
        stats.paired_cluster_bootstrap(tot, reference="z", n_boot=10)
    assert str(e.value) == "paired_cluster_bootstrap: reference 'z' is not one of x, y"
