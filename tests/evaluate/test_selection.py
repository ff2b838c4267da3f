"""Selection on validation (cds.evaluate.selection): the procedure reads the validation
admissions only, never a test stay, and picks the candidate with the best validation score."""

import numpy as np
import pytest

from cds.cohort.generate import generate_cohort
from cds.cohort.store import load_cohort
from cds.evaluate import selection
from cds.prepare import prepare
from cds.rl.config import preset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    home = tmp_path_factory.mktemp("sel")
    cohort = load_cohort(generate_cohort("synth_200", home=home))
    return cohort, prepare(cohort, seed=42)


def test_selection_never_touches_the_test_patients(data, monkeypatch):
    cohort, prep = data
    seen = []
    real = selection.admissions

    def spy(c, stay_ids=None):
        seen.append(np.asarray(stay_ids))
        return real(c, stay_ids)

    monkeypatch.setattr(selection, "admissions", spy)
    base = preset("default", "ddqn", max_steps=40, steps_per_epoch=20)
    out = selection.select_on_validation(cohort, prep, base, {"bcq 0.1": {"bcq_threshold": 0.1},
                                                              "bcq 0.5": {"bcq_threshold": 0.5}},
                                         repeats=1, seed=0, shield=False)
    assert len(seen) == 2 and all(np.array_equal(s, prep.split.val) for s in seen)
    used = np.concatenate(seen)
    assert not np.isin(used, prep.split.test).any()
    assert set(out["val_stays"]) == set(prep.split.val.tolist()) and out["split"] == "val"
    scores = {n: r["score"]["survival"] for n, r in out["candidates"].items()}
    assert out["chosen"] == max(scores, key=scores.get)
    assert out["candidates"]["bcq 0.5"]["config"]["bcq_threshold"] == 0.5
    assert all(r["score"]["patients"] == len(prep.split.val) for r in out["candidates"].values())


def test_selection_picks_the_best_and_breaks_ties_by_order(data, monkeypatch):
    cohort, prep = data
    fake = {0.1: 0.7, 0.2: 0.9, 0.3: 0.9}
    monkeypatch.setattr(selection, "train_offline", None)  # the injected trainer below is used instead
    monkeypatch.setattr(selection, "validation_score",
                        lambda c, p, pol, **kw: {"survival": fake[pol.threshold], "tcr": 0, "value": 0})

    class L:
        def __init__(self, t):
            self.threshold = t

    def train(tr, cfg, **kw):
        return L(cfg.bcq_threshold), []

    monkeypatch.setattr(selection, "ModelPolicy", lambda learner, feat, shield: learner)
    monkeypatch.setattr(selection, "SimulatorPolicy", lambda policy: policy)
    base = preset("default", "ddqn", max_steps=10)
    out = selection.select_on_validation(cohort, prep, base, {f"t{t}": {"bcq_threshold": t} for t in fake},
                                         train=train)
    assert out["chosen"] == "t0.2"  # 0.2 and 0.3 tie at 0.9: the first listed wins
    with pytest.raises(ValueError) as e:
        selection.select_on_validation(cohort, prep, base, {}, train=train)
    assert str(e.value) == selection.ERR_NO_CANDIDATES
    with pytest.raises(ValueError) as e:
        selection.select_on_validation(cohort, prep, base, {"a": {}}, criterion="ss", train=train)
    assert str(e.value) == "select_on_validation: criterion 'ss' is not one of survival, tcr, value"
