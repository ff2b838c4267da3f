"""Need-adjusted disparity: strata, within-stratum DP and DI by hand, and the adjustment statement."""

import math

import numpy as np
import pandas as pd
import pytest

from cds.fairness import ActionClass, Thresholds, audit_frame
from cds.fairness.need import ADJUSTMENT_TEXT, adjustment, sepsis_strata, within_strata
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
