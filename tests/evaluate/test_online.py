"""The online reference (cds.evaluate.online): what it simulates, its schedule, its
determinism, that it learns, and the headroom measured from it."""

import numpy as np
import pytest

from cds.cohort.generate import generate_cohort
from cds.cohort.store import load_cohort
from cds.evaluate import online
from cds.evaluate.evaluate import headroom_block
from cds.evaluate.online import OnlineConfig, train_online
from cds.evaluate.selection import validation_score
from cds.policy import ModelPolicy, SimulatorPolicy
from cds.prepare import prepare
from cds.rl.config import preset
from cds.simulator.policies import RandomPolicy

SMALL = OnlineConfig(transitions=60_000, gradient_steps=1_500, envs=400, seed=3)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    cohort = load_cohort(generate_cohort("synth_200", home=tmp_path_factory.mktemp("online")))
    return cohort, prepare(cohort, seed=42)


def test_epsilon_schedule_worked_example():
    c = OnlineConfig(transitions=1000, eps_start=1.0, eps_end=0.1, eps_decay=0.5)
    assert [c.epsilon(k) for k in (0, 250, 500, 900)] == pytest.approx([1.0, 0.55, 0.1, 0.1])
    with pytest.raises(ValueError, match="envs must be a whole number >= 1, got 0"):
        OnlineConfig(envs=0)
    with pytest.raises(ValueError, match=r"eps_end must be in \[0, 1\], got 1.5"):
        OnlineConfig(eps_end=1.5)


@pytest.mark.slow
def test_simulates_training_patients_only_learns_and_is_deterministic(data, monkeypatch):
    cohort, prep = data
    seen = []
    real = online.admissions
    monkeypatch.setattr(online, "admissions", lambda c, stay_ids=None: seen.append(stay_ids) or real(c, stay_ids))
    base = preset("default", "hybrid", max_steps=2000)
    learner, info = train_online(cohort, prep, base, SMALL)
    assert len(seen) == 1 and np.array_equal(np.sort(seen[0]), np.sort(prep.split.train))
    assert info["gradient_steps"] == SMALL.gradient_steps and info["transitions"] >= SMALL.transitions
    assert info["episodes"] == info["waves"] * SMALL.envs
    assert learner.config.bcq_threshold is None and learner.config.max_steps == SMALL.gradient_steps
    # it learns: validation survival well above a uniform random policy's on the same patients and seed
    mine = validation_score(cohort, prep, SimulatorPolicy(ModelPolicy(learner, prep.featurizer, shield=False)),
                            repeats=3, seed=0, gamma=0.99)
    rand = validation_score(cohort, prep, RandomPolicy(), repeats=3, seed=0, gamma=0.99)
    assert mine["survival"] > rand["survival"] + 0.05 and mine["tcr"] > rand["tcr"]
    # the same seed gives the same weights
    again, _ = train_online(cohort, prep, base, SMALL)
    for k, v in learner.tensors().items():
        assert np.array_equal(v.detach().numpy(), again.tensors()[k].detach().numpy()), k


def test_headroom_is_taken_from_the_better_reference():
    pol = {"hybrid": {"tcr": 0.56, "survival": 0.88}, "oracle": {"tcr": 0.70, "survival": 0.89},
           "online": {"tcr": 0.74, "survival": 0.90}}
    comp = {"vs_hybrid": {"tcr": {"oracle": {"delta": 0.14, "ci": [0.12, 0.16]},
                                  "online": {"delta": 0.18, "ci": [0.15, 0.21]}},
                          "survival": {"oracle": {"delta": 0.01, "ci": [0.0, 0.02]},
                                       "online": {"delta": 0.02, "ci": [0.01, 0.03]}}}}
    h = headroom_block(pol, comp)
    assert h["reference"] == "online" and h["tcr"] == {"delta": 0.18, "ci": [0.15, 0.21], "hybrid": 0.56,
                                                       "reference": 0.74}
    assert h["survival"]["delta"] == 0.02
    pol["online"]["tcr"] = 0.70  # a tie goes to the planner
    assert headroom_block(pol, comp)["reference"] == "oracle"
    del pol["online"], pol["oracle"]
    assert headroom_block(pol, comp) is None
