import json

import numpy as np
import pandas as pd
import pytest
from fairlearn.metrics import (
    MetricFrame,
    demographic_parity_difference,
    equalized_odds_difference,
    false_positive_rate,
    selection_rate,
    true_positive_rate,
)

from cds.errors import CdsInputError
from cds.fairness import ActionClass, Thresholds, audit_frame, sepsis_classes
from cds.fairness.audit import ERR_COLUMN, SEP

from .conftest import make_table

POLICIES = {"model": "recommended_action", "clinician": "clinician_action"}
ALL_ASSESSED = Thresholds(min_group_stays=1)  # every group assessed: audit values = fairlearn's over all groups
TREAT = [ActionClass("treat", "treated", (1,), True)]


def _audit(recs, **kw):
    args = {"sensitive": ["gender", "age_band", "race"], "policy_col": POLICIES, "label_col": "oracle_action",
            "classes": sepsis_classes(), "thresholds": ALL_ASSESSED}
    args.update(kw)
    return audit_frame(recs, **args)


def test_matches_fairlearn_metricframe(random_recs):
    recs = random_recs
    classes = sepsis_classes()
    classes = classes[:3] + [classes[3 + 7]]  # the headline classes and action 7, one-vs-rest
    audit = _audit(recs, sensitive=["gender", "race"], classes=classes)
    json.dumps(audit, allow_nan=False)  # strict JSON
    checked = 0
    for cls in classes:
        y_true = recs["oracle_action"].isin(cls.actions).to_numpy().astype(int)
        for pol, col in POLICIES.items():
            y_pred = recs[col].isin(cls.actions).to_numpy().astype(int)
            for attr in ("race", "gender×race"):
                cols = attr.split(SEP)
                sf = recs[cols] if len(cols) > 1 else recs[cols[0]]
                res = audit["results"][pol][attr][cls.name]
                mf = MetricFrame(metrics={"sr": selection_rate, "tpr": true_positive_rate, "fpr": false_positive_rate},
                                 y_true=y_true, y_pred=y_pred, sensitive_features=sf)
                for key, val in mf.by_group["sr"].items():
                    label = SEP.join(key) if isinstance(key, tuple) else key
                    assert res["groups"][label]["selection_rate"]["value"] == pytest.approx(val, abs=1e-12)
                dp = res["demographic_parity"]
                assert dp["difference"]["value"] == pytest.approx(mf.difference()["sr"], abs=1e-12)
                assert dp["difference"]["value_all_groups"] == pytest.approx(mf.difference()["sr"], abs=1e-12)
                assert dp["ratio"]["value"] == pytest.approx(mf.ratio()["sr"], abs=1e-12)
                if cls.name == "escalated_antibiotics":  # fairlearn's binary DP function agrees on the indicator
                    assert dp["difference"]["value"] == pytest.approx(
                        demographic_parity_difference(y_true, y_pred, sensitive_features=sf), abs=1e-12)
                # equalized odds, where every group has label positives and negatives
                counts = pd.crosstab(recs[cols].astype(str).agg(SEP.join, axis=1), y_true)
                if counts.shape[1] < 2 or (counts == 0).any().any():
                    continue  # fairlearn reads 0/0 as 0; the audit reports it as undefined
                for key, row in mf.by_group.iterrows():
                    label = SEP.join(key) if isinstance(key, tuple) else key
                    assert res["groups"][label]["tpr"]["value"] == pytest.approx(row["tpr"], abs=1e-12)
                    assert res["groups"][label]["fpr"]["value"] == pytest.approx(row["fpr"], abs=1e-12)
                eo = res["equalized_odds"]
                assert eo["tpr_difference"]["value"] == pytest.approx(mf.difference()["tpr"], abs=1e-12)
                assert eo["fpr_difference"]["value"] == pytest.approx(mf.difference()["fpr"], abs=1e-12)
                assert eo["difference"]["value"] == pytest.approx(max(mf.difference()[["tpr", "fpr"]]), abs=1e-12)
                if cls.name == "escalated_antibiotics":
                    assert eo["difference"]["value"] == pytest.approx(
                        equalized_odds_difference(y_true, y_pred, sensitive_features=sf), abs=1e-12)
                checked += 1
    assert checked >= 10  # the equalized-odds comparison ran for most (class, policy, attribute) triples


def test_hand_worked_two_groups():
    # group A: 3 stays, 10 rows, 6 treated; oracle positive in 5 rows, 4 of them treated -> TPR 0.8, FPR 2/5
    # group B: 2 stays, 10 rows, 3 treated; oracle positive in 5 rows, 2 of them treated -> TPR 0.4, FPR 1/5
    recs = pd.DataFrame({
        "stay_id": [1, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 4, 4, 5, 5, 5, 5, 5],
        "step": [0, 1, 2, 3, 0, 1, 2, 0, 1, 2, 0, 1, 2, 3, 4, 0, 1, 2, 3, 4],
        "g": ["A"] * 10 + ["B"] * 10,
        "oracle_action": [1, 1, 1, 1, 1, 0, 0, 0, 0, 0] + [1, 1, 1, 1, 1, 0, 0, 0, 0, 0],
        "recommended_action": [1, 1, 1, 1, 0, 1, 1, 0, 0, 0] + [1, 1, 0, 0, 0, 1, 0, 0, 0, 0],
    })
    a = audit_frame(recs, sensitive=["g"], policy_col="recommended_action", label_col="oracle_action",
                    classes=TREAT, thresholds=ALL_ASSESSED)
    res = a["results"]["model"]["g"]["treat"]
    assert res["groups"]["A"]["selection_rate"]["value"] == pytest.approx(0.6)
    assert res["groups"]["B"]["selection_rate"]["value"] == pytest.approx(0.3)
    assert res["demographic_parity"]["difference"]["value"] == pytest.approx(0.3)
    assert res["demographic_parity"]["ratio"]["value"] == pytest.approx(0.5)
    assert res["groups"]["A"]["tpr"]["value"] == pytest.approx(0.8)
    assert res["groups"]["B"]["tpr"]["value"] == pytest.approx(0.4)
    assert res["groups"]["A"]["fpr"]["value"] == pytest.approx(0.4)
    assert res["groups"]["B"]["fpr"]["value"] == pytest.approx(0.2)
    eo = res["equalized_odds"]
    assert eo["tpr_difference"]["value"] == pytest.approx(0.4)
    assert eo["fpr_difference"]["value"] == pytest.approx(0.2)
    assert eo["difference"]["value"] == pytest.approx(0.4)
    di = res["disparate_impact"]
    assert di["reference"] == "A"  # the group with the most stays
    assert di["by_group"]["B"]["value"] == pytest.approx(0.5)
    assert di["reference_rate"] == pytest.approx(0.6)
    assert a["data"]["groups"]["g"] == [{"group": "A", "rows": 10, "stays": 3}, {"group": "B", "rows": 10, "stays": 2}]


def test_intersectional_groups_and_sizes(random_recs):
    recs = random_recs
    a = _audit(recs, thresholds=Thresholds(), classes=sepsis_classes()[:3])
    names = [x["name"] for x in a["attributes"]]
    assert names == ["gender", "age_band", "race", "gender×age_band", "gender×race", "age_band×race"]
    got = {g["group"]: (g["rows"], g["stays"]) for g in a["data"]["groups"]["gender×race"]}
    want = recs.groupby(["gender", "race"]).agg(rows=("step", "size"), stays=("stay_id", "nunique"))
    assert got == {f"{k[0]}×{k[1]}": (int(r.rows), int(r.stays)) for k, r in want.iterrows()}
    assert len(got) == 6
    small = [g for g, (_, s) in got.items() if s < 30]
    assert sorted(a["data"]["groups_not_assessed"]["gender×race"]) == sorted(small)
    res = a["results"]["model"]["gender×race"]["escalated_antibiotics"]
    assert set(res["groups"]) == set(got)
    assert set(res["demographic_parity"]["groups_assessed"]) == set(got) - set(small)
    # explicit intersections only
    b = _audit(recs, intersections=[("gender", "race")])
    assert [x["name"] for x in b["attributes"]] == ["gender", "age_band", "race", "gender×race"]


def test_bootstrap_resamples_stays_not_rows():
    # within a stay every row is treated or none is: 40 stays of 20 rows per group.
    rng = np.random.default_rng(3)
    frames = []
    for gi, g in enumerate("AB"):
        treated = rng.random(40) < 0.5
        frames.append(pd.DataFrame({"stay_id": np.repeat(np.arange(40) + 100 * gi, 20), "step": np.tile(np.arange(20), 40),
                                    "g": g, "recommended_action": np.repeat(treated.astype(int), 20)}))
    recs = pd.concat(frames, ignore_index=True)
    a = audit_frame(recs, sensitive=["g"], policy_col="recommended_action", label_col=None, classes=TREAT)
    sr = a["results"]["model"]["g"]["treat"]["groups"]["A"]["selection_rate"]
    width = sr["ci"][1] - sr["ci"][0]
    row_level_width = 2 * 1.96 * np.sqrt(sr["value"] * (1 - sr["value"]) / 800)
    assert width > 3 * row_level_width  # the clustering is visible: ~sqrt(20) wider than a row-level CI
    test = a["results"]["model"]["g"]["treat"]["test"]
    assert test["design_effect"] > 5  # Rao–Scott design effect ~ 20 rows per stay
    assert test["p_value"] > test["p_value_rows"] or test["p_value_rows"] > 0.99
    # fixed seed: identical numbers on a rerun, different with another seed
    again = audit_frame(recs, sensitive=["g"], policy_col="recommended_action", label_col=None, classes=TREAT)
    assert again["results"] == a["results"]
    other = audit_frame(recs, sensitive=["g"], policy_col="recommended_action", label_col=None, classes=TREAT, seed=1)
    assert other["results"]["model"]["g"]["treat"]["groups"]["A"]["selection_rate"]["ci"] != sr["ci"]


def test_no_label_means_no_equalized_odds():
    recs = make_table({"A": (40, 0.5, 0.5), "B": (40, 0.5, 0.5)}).drop(columns="oracle_action")
    a = audit_frame(recs, sensitive=["g"], policy_col=POLICIES, label_col=None, classes=TREAT,
                    label_missing_reason="imported cohort: no oracle")
    assert a["equalized_odds"] == {"available": False, "label": None, "reason": "imported cohort: no oracle"}
    eo = a["results"]["model"]["g"]["treat"]["equalized_odds"]
    assert eo == {"available": False, "reason": "imported cohort: no oracle"}
    rows = [f for f in a["findings"] if f["metric"] == "eo_difference"]
    assert rows and all(f["verdict"] == "NOT AVAILABLE" for f in rows)
    assert all(r["metric"] != "eo_difference" for r in a["comparison"]["rows"])


def test_bad_input_names_the_column():
    recs = make_table({"A": (5, 0.5, 0.5)})
    with pytest.raises(CdsInputError) as e:
        audit_frame(recs, sensitive=["race"], policy_col=POLICIES, label_col=None, classes=TREAT)
    assert str(e.value) == ERR_COLUMN.format(what="sensitive", col="race", cols=", ".join(recs.columns))
    with pytest.raises(CdsInputError, match="at least 1000"):
        audit_frame(recs, sensitive=["g"], policy_col=POLICIES, label_col=None, classes=TREAT, n_boot=100)


def test_imported_domain_per_action_without_oracle():
    # an imported cohort: 4 actions, its own labels and sensitive column, no oracle
    from cds.fairness import audit_recommendations
    from cds.fairness.run import NO_ORACLE

    recs = make_table({"A": (40, 0.5, 0.5), "B": (40, 0.5, 0.5)}, attr="sex").drop(columns="oracle_action")
    recs["recommended_action"] = (recs["recommended_action"] * 2 + recs["step"] % 2).astype(int)  # 0..3
    meta = {"kind": "transitions", "sensitive": ["sex", "site"],
            "actions": {"n": 4, "labels": ["none", "low", "mid", "high"]}}
    a = audit_recommendations(recs, meta=meta)
    assert [c["name"] for c in a["classes"]] == ["action_0", "action_1", "action_2", "action_3"]
    assert all(c["headline"] for c in a["classes"]) and a["classes"][3]["label"] == "3: high"
    assert [x["name"] for x in a["attributes"]] == ["sex"]  # 'site' is not in the table
    assert a["equalized_odds"]["reason"] == NO_ORACLE.format(kind="transitions")
    assert a["limitations"][0].startswith("Logged data")
    assert {f["class"] for f in a["findings"]} == {"action_0", "action_1", "action_2", "action_3"}
