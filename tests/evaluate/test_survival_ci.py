"""cds train's simulator figures: intervals that resample patients, not episodes."""

import numpy as np
import pytest
from statsmodels.stats.proportion import proportion_confint

from cds.evaluate.survival import clustered_ratio, rollout_summary
from cds.simulator.env import Rollout


def test_repeated_episodes_of_a_patient_add_no_information():
    """Five identical rollouts per patient: the patient interval is the one of a single
    rollout each (a Wilson interval over episodes would shrink by about sqrt(5))."""
    rng = np.random.default_rng(3)
    once = (rng.random(400) < 0.7).astype(float)
    one = clustered_ratio(once, np.ones(400), np.arange(400), 400, seed=1)
    five = clustered_ratio(np.tile(once, 5), np.ones(2000), np.tile(np.arange(400), 5), 400, seed=1)
    assert five["value"] == pytest.approx(one["value"]) and five["ci"] == pytest.approx(one["ci"])
    assert five["n"] == 2000 and five["patients"] == 400
    wilson = proportion_confint(int(once.sum()) * 5, 2000, method="wilson")
    assert (five["ci"][1] - five["ci"][0]) > 1.8 * (wilson[1] - wilson[0])


def test_interval_covers_and_matches_the_binomial_width_for_independent_patients():
    """One episode per patient: the bootstrap interval is close to Wilson's (n = 2,000)."""
    x = (np.random.default_rng(0).random(2000) < 0.3).astype(float)
    r = clustered_ratio(x, np.ones(2000), np.arange(2000), 2000, seed=0)
    lo, hi = proportion_confint(int(x.sum()), 2000, method="wilson")
    assert r["ci"][0] <= r["value"] <= r["ci"][1]
    assert r["ci"][0] == pytest.approx(lo, abs=0.006) and r["ci"][1] == pytest.approx(hi, abs=0.006)


def test_rollout_summary_by_hand():
    """Two patients, two episodes each, three blocks; worked out by hand."""
    f, t = False, True
    in_icu = np.array([[t, t, t], [t, f, f], [t, t, f], [t, t, t]])
    unsafe = np.array([[f, t, f], [f, f, f], [f, f, f], [t, f, f]])
    r = Rollout(actions=np.zeros((4, 3), int), rewards=np.array([[0, 0, 1.0], [-1, 0, 0], [0, 1, 0], [0, 0, 0]]),
                unsafe=unsafe, critical=np.zeros((4, 3), bool), in_icu=in_icu,
                behaviour_prob=np.full((4, 3), np.nan), died=np.array([f, t, f, f]),
                discharged=np.array([t, f, t, f]), timeout=np.array([f, f, f, t]), length=np.array([3, 1, 2, 3]))
    s = rollout_summary(r, np.array([0, 1, 0, 1]), 2, n_boot=200, seed=0)
    assert s["survival"]["value"] == 0.75 and s["tcr"]["value"] == 0.5
    assert s["ss"]["value"] == pytest.approx(7 / 9) and s["ss"]["n"] == 9  # 9 blocks in the ICU, 2 unsafe
    assert s["episodes"] == 4 and s["mean_return"] == 0.25 and s["er"] == {"value": 0.0, "n": 9}
    # patient 0 (episodes 0, 2) always discharged, patient 1 never: resampling 2 patients gives 0, 0.5 or 1
    assert s["tcr"]["patients"] == 2 and s["tcr"]["ci"] == [0.0, 1.0]
