import math

import pytest

from cds.fairness import (
    AMPLIFIES,
    FAIL,
    INCONCLUSIVE,
    INHERITS,
    PASS,
    REDUCES,
    SIMILAR,
    ActionClass,
    Thresholds,
    audit_frame,
    ci_verdict,
    combine,
    compare_effect,
    judge,
)
from cds.fairness.verdict import UNCLEAR

from .conftest import make_table

DP = (0.0, 0.1)
DI = (0.8, 1.25)
TREAT = [ActionClass("treat", "treated", (1,), True)]
POLICIES = {"model": "recommended_action", "clinician": "clinician_action"}


@pytest.mark.parametrize("lo, hi, band, want", [
    (0.01, 0.05, DP, PASS),
    (0.0, 0.1, DP, PASS),  # the band is closed
    (0.12, 0.30, DP, FAIL),
    (0.05, 0.20, DP, INCONCLUSIVE),
    (0.85, 1.10, DI, PASS),
    (0.50, 0.75, DI, FAIL),
    (1.30, 1.90, DI, FAIL),
    (0.70, 0.90, DI, INCONCLUSIVE),
    (math.nan, 0.05, DP, INCONCLUSIVE),
    (None, None, DP, INCONCLUSIVE),
])
def test_ci_verdict(lo, hi, band, want):
    assert ci_verdict(lo, hi, band) == want


def test_judge_group_sizes():
    big = {"A": 200, "B": 150}
    assert judge(0.01, 0.05, band=DP, group_stays=big, min_stays=30) == (PASS, "95% CI [0.010, 0.050] inside [0, 0.1]")
    assert judge(0.2, 0.4, band=DP, group_stays=big, min_stays=30)[0] == FAIL
    # a tiny group alone can never raise a FAIL: nothing left to compare
    v, why = judge(0.5, 0.9, band=DP, group_stays={"A": 200, "B": 5}, min_stays=30)
    assert v == INCONCLUSIVE and why == "too few stays to assess: B (5 stays) < 30"
    # a pass among the large groups cannot vouch for the tiny one
    v, why = judge(0.01, 0.05, band=DP, group_stays={**big, "C": 5}, min_stays=30)
    assert v == INCONCLUSIVE and "not assessed: C (5 stays)" in why
    # a clear disparity among the large groups stands
    assert judge(0.2, 0.4, band=DP, group_stays={**big, "C": 5}, min_stays=30)[0] == FAIL


def test_combine_and_effect():
    assert combine([PASS, PASS]) == PASS
    assert combine([PASS, INCONCLUSIVE]) == INCONCLUSIVE
    assert combine([INCONCLUSIVE, FAIL, PASS]) == FAIL
    assert combine([]) == INCONCLUSIVE
    assert compare_effect(0.02, 0.2, model_verdict=FAIL, clinician_verdict=PASS) == AMPLIFIES
    assert compare_effect(-0.2, -0.01, model_verdict=PASS, clinician_verdict=FAIL) == REDUCES
    assert compare_effect(-0.05, 0.05, model_verdict=FAIL, clinician_verdict=FAIL) == INHERITS
    assert compare_effect(-0.05, 0.05, model_verdict=PASS, clinician_verdict=PASS) == SIMILAR
    assert compare_effect(math.nan, 0.1, model_verdict=PASS, clinician_verdict=PASS) == UNCLEAR


def _dp(a, policy="model"):
    return a["results"][policy]["g"]["treat"]["demographic_parity"]["difference"]


def _di(a, policy="model"):
    return a["results"][policy]["g"]["treat"]["disparate_impact"]


def _run(spec, **kw):
    return audit_frame(make_table(spec, seed=11), sensitive=["g"], policy_col=POLICIES, label_col="oracle_action",
                       classes=TREAT, **kw)


def test_constructed_groups_pass_fail_and_tiny():
    # clear pass: two large groups with the same rate (the model), clear fail: 0.8 vs 0.2 (the clinicians)
    a = _run({"A": (200, 0.5, 0.8), "B": (200, 0.5, 0.2)})
    assert _dp(a)["verdict"] == PASS and _dp(a)["ci"][1] <= 0.1
    assert _di(a)["verdict"] == PASS
    assert _dp(a, "clinician")["verdict"] == FAIL and _dp(a, "clinician")["ci"][0] > 0.1
    assert _di(a, "clinician")["verdict"] == FAIL and _di(a, "clinician")["by_group"]["B"]["ci"][1] < 0.8
    eo = a["results"]["clinician"]["g"]["treat"]["equalized_odds"]
    assert eo["difference"]["verdict"] == FAIL  # the oracle is random: the clinicians' TPR and FPR both differ
    # inherit / amplify / reduce: the model is fair where the clinicians are not
    rows = {(r["metric"]): r for r in a["comparison"]["rows"]}
    assert rows["dp_difference"]["effect"] == REDUCES and rows["disparate_impact"]["effect"] == REDUCES
    # a tiny group with an extreme rate gives INCONCLUSIVE, not a false alarm
    b = _run({"A": (200, 0.5, 0.5), "B": (200, 0.5, 0.5), "T": (5, 1.0, 1.0)})
    assert _dp(b)["verdict"] == INCONCLUSIVE and "T (5 stays)" in _dp(b)["reason"]
    assert _di(b)["by_group"]["T"]["verdict"] == INCONCLUSIVE
    assert _di(b)["verdict"] == INCONCLUSIVE
    assert b["results"]["model"]["g"]["treat"]["groups"]["T"]["selection_rate"]["value"] == 1.0
    c = _run({"A": (200, 0.5, 0.5), "T": (5, 1.0, 1.0)})
    assert _dp(c)["verdict"] == INCONCLUSIVE and _di(c)["verdict"] == INCONCLUSIVE
    assert all(f["verdict"] == INCONCLUSIVE for f in c["findings"])


def test_thresholds_are_reported_and_configurable():
    a = _run({"A": (40, 0.5, 0.5), "B": (40, 0.5, 0.5)}, thresholds=Thresholds(dp_difference=0.2, min_group_stays=50))
    assert a["settings"]["thresholds"] == {"dp_difference": [0.0, 0.2], "eo_difference": [0.0, 0.1],
                                           "disparate_impact": [0.8, 1.25], "min_group_stays": 50}
    assert _dp(a)["verdict"] == INCONCLUSIVE  # both groups under 50 stays
    with pytest.raises(ValueError):
        Thresholds(di_band=(1.1, 1.3))
