"""Error control and power of the verdicts: hand-worked answers and statsmodels agreement."""

import math

import numpy as np
import pytest
from scipy.stats import norm
from statsmodels.stats.multitest import multipletests

from cds.fairness import ActionClass, Thresholds, audit_frame
from cds.fairness import power
from cds.fairness.verdict import FAIL, INCONCLUSIVE, PASS

from .conftest import make_table

POLICIES = {"model": "recommended_action", "clinician": "clinician_action"}


def test_holm_hand_worked():
    # sorted 0.01, 0.03, 0.04: 0.01*3 = 0.03, 0.03*2 = 0.06, max(0.04*1, 0.06) = 0.06
    reject, adj = power.holm([0.01, 0.04, 0.03], alpha=0.05)
    assert reject == [True, False, False]
    assert adj == pytest.approx([0.03, 0.06, 0.06])
    assert adj == pytest.approx(list(multipletests([0.01, 0.04, 0.03], method="holm")[1]))


def test_excess_tests_bias_corrected_z():
    boot = np.array([0.02, 0.04, 0.06, 0.08])  # mean 0.05, sd 0.02582
    est, se, pf, pp = power.excess_tests(0.03, boot)
    assert est == pytest.approx(2 * 0.03 - 0.05)
    assert se == pytest.approx(np.std(boot, ddof=1))
    assert pf == pytest.approx(norm.sf(0.01 / np.std(boot, ddof=1)))
    assert pf + pp == pytest.approx(1.0)
    assert power.excess_tests(float("nan"), boot) == (None, None, None, None)
    many_nan = np.r_[boot, [np.nan] * 4]  # half the resamples undefined
    assert power.excess_tests(0.03, many_nan)[2] is None


def test_detectable_effect_agrees_with_statsmodels():
    from statsmodels.stats.power import NormalIndPower

    for n1, n2, a in ((100, 200, 0.05), (37, 5000, 0.05 / 300), (12000, 9000, 1e-5)):
        want = NormalIndPower().solve_power(effect_size=None, nobs1=n1, alpha=a, power=0.8, ratio=n2 / n1,
                                            alternative="larger")
        assert power.detectable_effect(n1, n2, alpha=a) == pytest.approx(want, rel=1e-4)  # its root search


def test_mdd_matches_the_hand_formula():
    # MDD = tol + (z_{1-a} + z_{0.8}) sqrt(pbar (1 - pbar) (1/n1 + 1/n2))
    n1, n2, p1, p2, a = 120.0, 400.0, 0.3, 0.4, 0.05 / 50
    want = 0.1 + (norm.ppf(1 - a) + norm.ppf(0.8)) * math.sqrt(0.35 * 0.65 * (1 / n1 + 1 / n2))
    got = power.mdd_difference(tolerance=0.1, n1=n1, n2=n2, p1=p1, p2=p2, alpha=a)
    assert got == pytest.approx(want, rel=1e-5)
    # DI: 0.8 exp(-(z_{1-a} + z_{0.8}) sqrt((1 - p)/p (1/n_g + 1/n_ref)))
    want_di = 0.8 * math.exp(-(norm.ppf(1 - a) + norm.ppf(0.8)) * math.sqrt(0.6 / 0.4 * (1 / 90 + 1 / 500)))
    assert power.mdd_ratio(low=0.8, n_group=90, n_ref=500, p_ref=0.4, alpha=a) == pytest.approx(want_di, rel=1e-5)
    # more patients, smaller MDD; a rate of 0 or 1 has none
    assert power.mdd_difference(tolerance=0.1, n1=4 * n1, n2=4 * n2, p1=p1, p2=p2, alpha=a) < got
    assert power.mdd_difference(tolerance=0.1, n1=n1, n2=n2, p1=0.0, p2=0.0, alpha=a) is None


def test_effective_size_is_rows_over_the_design_effect():
    rng = np.random.default_rng(0)
    p, rows, deff = 0.3, 2000, 4.0
    boot = rng.normal(p, math.sqrt(deff * p * (1 - p) / rows), 20000)
    assert power.effective_size(p, rows, boot) == pytest.approx(rows / deff, rel=0.03)
    assert power.effective_size(p, rows, np.full(10, p)) == rows  # no spread: no clustering to correct for


TREAT = [ActionClass("treat", "treated", (1,), True)]


def test_family_wise_verdicts_and_mdd_sentence():
    # model: equal rates (PASS); clinicians: 0.7 vs 0.3 (FAIL); few stays: INCONCLUSIVE with the MDD
    a = audit_frame(make_table({"A": (300, 0.5, 0.7), "B": (300, 0.5, 0.3)}, seed=2, rows_per_stay=4),
                    sensitive=["g"], policy_col=POLICIES, label_col="oracle_action", classes=TREAT)
    dp = {p: a["results"][p]["g"]["treat"]["demographic_parity"]["difference"] for p in POLICIES}
    assert dp["model"]["verdict"] == PASS and dp["clinician"]["verdict"] == FAIL
    t = dp["clinician"]["test"]
    assert t["method"] == "holm" and t["family_size"] == 3  # DP, EO and DI of the one class
    assert t["p_fail_adjusted"] < 0.05 and dp["clinician"]["reason"].startswith("above the tolerance")
    assert a["settings"]["verdicts"]["family_size"] == {"model": 3, "clinician": 3}
    small = audit_frame(make_table({"A": (35, 0.5, 0.5), "B": (35, 0.6, 0.6)}, seed=3, rows_per_stay=4),
                        sensitive=["g"], policy_col=POLICIES, label_col=None, classes=TREAT)
    e = small["results"]["model"]["g"]["treat"]["demographic_parity"]["difference"]
    assert e["verdict"] == INCONCLUSIVE
    assert f"a DP difference up to {e['mdd']:.2f} could go undetected" in e["reason"]
    assert 0.1 < e["mdd"] < 1.0
    f = next(x for x in small["findings"] if x["policy"] == "model" and x["metric"] == "dp_difference")
    assert f["mdd"] == e["mdd"]


def test_no_false_fail_across_many_exchangeable_groups_and_classes():
    # 8 groups x 6 classes, every group the same: no FAIL among the 2 x 6 x 2 findings
    rng = np.random.default_rng(5)
    n_stays, rows = 1600, 5
    import pandas as pd

    recs = pd.DataFrame({"stay_id": np.repeat(np.arange(n_stays), rows), "step": np.tile(np.arange(rows), n_stays),
                         "g": np.repeat(rng.choice(list("ABCDEFGH"), n_stays), rows)})
    recs["recommended_action"] = rng.integers(0, 6, len(recs))
    recs["clinician_action"] = rng.integers(0, 6, len(recs))
    classes = [ActionClass(f"a{k}", f"action {k}", (k,), True) for k in range(6)]
    a = audit_frame(recs, sensitive=["g"], policy_col=POLICIES, label_col=None, classes=classes,
                    thresholds=Thresholds(dp_difference=0.05))
    assert not [f for f in a["findings"] if f["verdict"] == FAIL]
