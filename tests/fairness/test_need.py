"""Need-adjusted disparity: strata, within-stratum DP and DI by hand, the Mantel–Haenszel pooled
comparison against statsmodels and by hand, and the adjustment statement."""

import math

import numpy as np
import pandas as pd
import pytest
from statsmodels.stats.contingency_tables import StratifiedTable

from cds.fairness import ActionClass, Thresholds, audit_frame
from cds.fairness.need import (ADJUSTMENT_TEXT, ALL_STRATA, adjustment, mh_risk_difference, mh_risk_ratio, pool_of,
                               sepsis_strata, within_strata)
from cds.fairness.verdict import FAIL, PASS

POLICIES = {"model": "recommended_action", "clinician": "clinician_action"}
TREAT = [ActionClass("treat", "treated", (1,), True)]


def test_sepsis_strata_labels():
    got = sepsis_strata(np.array([0, 0, 3, 5, 1]), np.array([1.5, 4.0, 2.0, np.nan, 3.9]))
    assert list(got) == ["admission, lactate < 2", "admission, lactate ≥ 4", "later, lactate 2–4",
                         "later, lactate < 2", "later, lactate 2–4"]


def test_within_strata_hand_worked():
    # 2 groups x 2 strata x 1 class; group 0 is the reference
    sr = np.array([[[0.8], [0.2]], [[0.4], [0.2]]])  # (G, S, C)
    boot = np.repeat(sr[None], 5, axis=0)
    w = within_strata(sr, boot, np.ones((2, 2), bool), 0, (0.8, 1.25))
    assert w["dp_pt"][:, 0] == pytest.approx([0.4, 0.0])
    assert w["di_pt"][:, 0] == pytest.approx([0.5, 1.0])
    assert w["di_excess_pt"][:, 0] == pytest.approx([math.log(0.8) - math.log(0.5), -math.log(1.25)])
    assert list(w["di_group"][:, 0]) == [1, 1]
    # an unassessed cell leaves its stratum without a comparison
    ok = np.array([[True, True], [True, False]])
    w = within_strata(sr, boot, ok, 0, (0.8, 1.25))
    assert np.isnan(w["dp_pt"][1, 0]) and w["di_group"][1, 0] == -1
    # the lowest and highest group of each stratum's DP: group 1 is lower in stratum 0, a tie in stratum 1
    w = within_strata(sr, boot, np.ones((2, 2), bool), 0, (0.8, 1.25))
    assert list(w["dp_low"][:, 0]) == [1, 0] and list(w["dp_high"][:, 0]) == [0, 0]


# Two strata; the group selects a of n1 rows, the reference group c of n0.
#   stratum 1: a = 10 of 20, c = 30 of 40 (N = 60);  stratum 2: a = 5 of 50, c = 20 of 100 (N = 150)
# RR_MH = (10·40/60 + 5·100/150) / (30·20/60 + 20·50/150) = (20/3 + 10/3) / (10 + 20/3) = 10 / (50/3) = 0.6
# RD_MH = Σ (a·n0 − c·n1)/N / Σ n1·n0/N = (−200/60 − 500/150) / (800/60 + 5000/150) = (−20/3) / (140/3) = −1/7
HAND = {"a": [10, 5], "n1": [20, 50], "c": [30, 20], "n0": [40, 100]}


def test_mantel_haenszel_by_hand_and_against_statsmodels():
    a, n1, c, n0 = (np.array(HAND[k], float) for k in ("a", "n1", "c", "n0"))
    assert float(mh_risk_ratio(a, n1, c, n0)) == pytest.approx(0.6)
    assert float(mh_risk_difference(a, n1, c, n0)) == pytest.approx(-1 / 7)
    tables = [np.array([[a[s], n1[s] - a[s]], [c[s], n0[s] - c[s]]]) for s in range(2)]
    assert float(mh_risk_ratio(a, n1, c, n0)) == pytest.approx(StratifiedTable(tables).riskratio_pooled)
    # vectorised over leading axes (the bootstrap's): each row is its own pooled estimate
    rng = np.random.default_rng(3)
    A, N1 = rng.integers(1, 40, (6, 4)).astype(float), rng.integers(40, 80, (6, 4)).astype(float)
    Cc, N0 = rng.integers(1, 40, (6, 4)).astype(float), rng.integers(40, 80, (6, 4)).astype(float)
    got = mh_risk_ratio(A, N1, Cc, N0)
    for r in range(6):
        t = [np.array([[A[r, s], N1[r, s] - A[r, s]], [Cc[r, s], N0[r, s] - Cc[r, s]]]) for s in range(4)]
        assert got[r] == pytest.approx(StratifiedTable(t).riskratio_pooled)
    # a stratum one group lacks weighs nothing; none shared: undefined
    assert float(mh_risk_ratio([10, 7], [20, 0], [30, 9], [40, 9])) == pytest.approx(0.5 / 0.75)
    assert np.isnan(mh_risk_ratio([1], [0], [1], [5])) and np.isnan(mh_risk_difference([1], [0], [1], [5]))
    # one stratum: the plain ratio and difference of the rates
    assert float(mh_risk_ratio([10], [20], [30], [40])) == pytest.approx(0.5 / 0.75)
    assert float(mh_risk_difference([10], [20], [30], [40])) == pytest.approx(-0.25)


def test_pools_are_the_decision_stages():
    assert pool_of("admission, lactate < 2") == "admission" and pool_of("later, lactate ≥ 4") == "later"
    assert pool_of("mild") == ALL_STRATA


def test_adjustment_statements():
    assert adjustment(FAIL, FAIL) == "survives" and adjustment(FAIL, PASS) == "explained"
    assert adjustment(PASS, FAIL) == "revealed" and adjustment(PASS, PASS) == "none"
    assert adjustment(FAIL, "INCONCLUSIVE") == "unclear"
    assert set(ADJUSTMENT_TEXT) == {"survives", "explained", "revealed", "none", "unclear"}


def _case_mix_table(seed=0, n=1200):
    """Group B is sicker (more rows in the severe stratum); within a stratum both groups are
    treated alike by the model, and the clinicians treat B less within each stratum."""
    rng = np.random.default_rng(seed)
    g = np.where(rng.random(n) < 0.6, "A", "B")  # A has the most stays: the reference group
    rows = 6
    stay = np.repeat(np.arange(n), rows)
    grp = np.repeat(g, rows)
    severe = rng.random(n * rows) < np.where(grp == "B", 0.7, 0.2)
    model = (rng.random(n * rows) < np.where(severe, 0.8, 0.2)).astype(int)
    clin = (rng.random(n * rows) < np.where(severe, 0.8, 0.2) - np.where(grp == "B", 0.15, 0.0)).astype(int)
    return pd.DataFrame({"stay_id": stay, "step": np.tile(np.arange(rows), n), "g": grp,
                         "need": np.where(severe, "severe", "mild"), "recommended_action": model,
                         "clinician_action": clin})


def test_case_mix_is_explained_and_a_hidden_disparity_revealed():
    a = audit_frame(_case_mix_table(), sensitive=["g"], policy_col=POLICIES, label_col=None, classes=TREAT,
                    strata_col="need", strata_note="test strata", thresholds=Thresholds(min_group_stays=30))
    rows = {(r["policy"], r["metric"]): r for r in a["need_adjusted"]["rows"]}
    # the model's raw DP (~0.30 from case mix) FAILs, but not within strata: explained by need
    m = rows[("model", "dp_difference")]
    assert m["raw_verdict"] == FAIL and m["verdict"] == PASS and m["adjustment"] == "explained"
    # the clinicians: the raw rates nearly match (case mix offsets the bias), within strata B gets less
    c = a["results"]["clinician"]["g"]["treat"]["need_adjusted"]
    assert c["by_stratum"]["mild"]["disparate_impact"]["group"] == "B"
    assert c["by_stratum"]["mild"]["disparate_impact"]["verdict"] == FAIL  # 0.05 / 0.2 = 0.25
    assert rows[("clinician", "disparate_impact")]["verdict"] == FAIL
    assert a["need_adjusted"]["note"] == "test strata"
    # the need-adjusted verdict is the pooled one: the Mantel–Haenszel risk ratio of B against A over
    # both strata (one pool), as statsmodels computes it from the table's counts
    t = _case_mix_table()
    tables = []
    for s in ("mild", "severe"):
        m = t["need"] == s
        b, r = t[m & (t["g"] == "B")]["clinician_action"], t[m & (t["g"] == "A")]["clinician_action"]
        tables.append(np.array([[b.sum(), len(b) - b.sum()], [r.sum(), len(r) - r.sum()]], float))
    pooled = c["pooled"][ALL_STRATA]
    assert pooled["strata"] == ["mild", "severe"] and pooled["reference"] == "A"
    rr = pooled["risk_ratio"]["by_group"]["B"]
    assert rr["value"] == pytest.approx(StratifiedTable(tables).riskratio_pooled)
    assert rr["ci"][0] < rr["value"] < rr["ci"][1] and rr["direction"] == "lower"
    assert rr["verdict"] == FAIL and rr["test"]["family_size"] == a["settings"]["verdicts"]["family_size"]["clinician"]
    di = rows[("clinician", "disparate_impact")]
    assert di["group"] == "B" and di["pool"] == ALL_STRATA and di["value"] == pytest.approx(rr["value"])
    assert di["within_strata"]["verdict"] == FAIL and di["within_strata"]["group"] == "B"
    # the pooled risk difference: B is about 0.15 below A within strata, beyond the DP tolerance of 0.10
    rd = pooled["risk_difference"]["by_group"]["B"]
    assert -0.2 < rd["value"] < -0.1 and rd["direction"] == "lower"
    assert c["by_stratum"]["mild"]["dp_difference"]["lowest_group"] == "B"
    # the model treats both groups alike within strata: its pooled comparisons PASS
    mp = a["results"]["model"]["g"]["treat"]["need_adjusted"]["pooled"][ALL_STRATA]
    assert mp["risk_ratio"]["by_group"]["B"]["verdict"] == PASS
    assert mp["risk_difference"]["by_group"]["B"]["verdict"] == PASS


def test_page_one_names_the_pooled_failing_group_and_its_direction():
    from cds.fairness.report import need_highlights, need_rows

    a = audit_frame(_case_mix_table(), sensitive=["g"], policy_col=POLICIES, label_col=None, classes=TREAT,
                    strata_col="need", thresholds=Thresholds(min_group_stays=30))
    row = next(r for r in a["need_adjusted"]["rows"] if r["policy"] == "clinician"
               and r["metric"] == "disparate_impact")
    assert row["adjustment"] in ("revealed", "survives")
    text = " ".join(need_highlights(a))
    assert f"Clinicians: {ADJUSTMENT_TEXT[row['adjustment']]}" in text
    assert f"g (B below A, {ALL_STRATA}: RR {row['value']:.2f}): treated, Disparate impact" in text
    shown = next(r for r in need_rows(a) if r["policy"] == "Clinicians" and r["metric"] == "Disparate impact")
    assert shown["where"] == f"B vs A, {ALL_STRATA}" and shown["pooled_as"] == "RR"
    assert shown["worst_stratum"].endswith("FAIL") and "B, mild" in shown["worst_stratum"]
