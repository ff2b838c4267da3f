import numpy as np
import pandas as pd
import pytest

from cds.cohort.generate import generate_cohort
from cds.cohort.store import load_cohort
from cds.errors import CdsLoadError
from cds.prepare import Featurizer, build_transitions, prepare, split_stays
from cds.prepare.featurizer import carry_forward


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    return load_cohort(generate_cohort("synth_400", home=tmp_path_factory.mktemp("c")))


def test_carry_forward_by_hand():
    tl = pd.DataFrame({"stay_id": [1, 1, 1, 2, 2], "step": [0, 1, 2, 0, 1],
                       "x": [1.0, np.nan, 3.0, np.nan, 5.0]})
    got = carry_forward(tl, ["x"])[:, 0]
    np.testing.assert_array_equal(got, [1.0, 1.0, 3.0, np.nan, 5.0])  # never carried across stays


def test_split_by_patient_stratified(cohort):
    s = split_stays(cohort.stays, seed=42)
    sets = [set(s.train), set(s.val), set(s.test)]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert len(s.train) + len(s.val) + len(s.test) == len(cohort.stays)
    assert abs(len(s.train) / 400 - 0.70) < 0.01 and abs(len(s.test) / 400 - 0.15) < 0.01
    y = cohort.stays.set_index("stay_id")["outcome"]
    rates = [y.loc[part].mean() for part in (s.train, s.val, s.test)]
    assert max(rates) - min(rates) < 0.05
    again = split_stays(cohort.stays, seed=42)
    assert np.array_equal(again.test, s.test)
    assert not np.array_equal(split_stays(cohort.stays, seed=1).test, s.test)


def test_featurizer_fitted_on_train_only(cohort):
    p = prepare(cohort, seed=42)
    tl = cohort.timeline
    train = tl[tl.stay_id.isin(p.split.train)]
    test = tl[tl.stay_id.isin(p.split.test)].copy()
    # corrupting test data changes nothing in the fitted featurizer
    refit = Featurizer.fit(train, cohort.features)
    assert refit == p.featurizer
    test.loc[:, "HR"] = 250.0
    both = pd.concat([train, test])
    assert Featurizer.fit(both, cohort.features) != p.featurizer
    # medians are the training medians
    med = np.nanmedian(carry_forward(train, cohort.features), axis=0)
    np.testing.assert_allclose(p.featurizer.medians, med)
    # the training states are z-scored; test states only approximately
    assert np.allclose(p.train.obs.mean(axis=0), 0, atol=1e-4)


def test_state_at_t_does_not_depend_on_action_at_t(cohort):
    p = prepare(cohort, seed=42)
    tl = cohort.timeline[cohort.timeline.stay_id.isin(p.split.test)].copy()
    a = build_transitions(tl, p.featurizer)
    tl["action"] = (tl["action"] + 1) % 15
    for col in ("antibiotic_level", "fluid_level", "input_4hourly", "reward", "behaviour_prob"):
        tl[col] = 0
    b = build_transitions(tl, p.featurizer)
    np.testing.assert_array_equal(a.obs, b.obs)
    assert not set(p.featurizer.names) & {"action", "antibiotic_level", "fluid_level", "input_4hourly", "reward"}


def test_sensitive_attributes_out_by_default_in_by_flag(cohort):
    p = prepare(cohort)
    assert p.featurizer.names == cohort.features
    q = prepare(cohort, include_sensitive=True)
    assert q.featurizer.n_features > 32 and any(n.startswith("race=") for n in q.featurizer.names)
    assert q.train.obs.shape[1] == q.featurizer.n_features


def test_transitions_next_obs_and_ends(cohort):
    p = prepare(cohort)
    t = p.train
    same_stay = np.r_[t.stay_id[1:] == t.stay_id[:-1], False]
    np.testing.assert_array_equal(t.next_obs[same_stay], t.obs[1:][same_stay[:-1]])
    last = ~same_stay
    assert ((t.terminal[last] == 1) | t.timeout[last]).all()
    assert (t.terminal[~last] == 0).all() and not t.timeout[~last].any()


def test_featurizer_json_round_trip(tmp_path, cohort):
    p = prepare(cohort, include_sensitive=True)
    path = p.featurizer.save(tmp_path / "featurizer.json")
    back = Featurizer.load(path)
    assert back == p.featurizer
    tl = cohort.timeline.head(50)
    attrs = tl[["stay_id"]].merge(cohort.stays, on="stay_id")
    np.testing.assert_array_equal(back.transform(tl, attrs), p.featurizer.transform(tl, attrs))
    x = p.featurizer.clinical(tl)
    np.testing.assert_allclose(p.featurizer.unscale(p.featurizer.scale(x, attrs)), x, rtol=1e-4)
    (tmp_path / "bad.json").write_text('{"version": 99}')
    with pytest.raises(CdsLoadError, match="featurizer version 99 is not supported"):
        Featurizer.load(tmp_path / "bad.json")
