"""Planner regret (cds.evaluate.evaluate.planner_regret) on real simulator rollouts: zero for the
planner's own greedy policy, positive for random actions, and the planner's one-block values by hand."""

import numpy as np
import pytest

from cds.evaluate import regret as ev
from cds.simulator import physiology as phys
from cds.simulator.env import SimConfig, rollout
from cds.simulator.policies import RandomPolicy, planner_values
from cds.simulator.rewards import RewardConfig
from cds.simulator.safety import is_unsafe


def _admissions(n=60, seed=0):
    rng = np.random.default_rng(seed)
    params, state = phys.sample_admission(rng.uniform(30, 90, n), rng.integers(0, 10, n), rng)
    demo = {"race": np.array(["WHITE"] * n)}
    return params, state, demo


class PlannerGreedy:
    """Takes the planner's argmax in every block: its regret is 0 by construction."""

    deterministic = True

    def reset(self, view):
        pass

    def act(self, view, rng=None):
        return planner_values(view.state, view.params, blocks_left=SimConfig().max_steps - view.t).argmax(axis=1), None


def test_planner_values_one_block_by_hand():
    params, state, _ = _admissions(n=5)
    q = planner_values(state, params, blocks_left=1, gamma=0.9)
    rc = RewardConfig()
    for a in (0, 7, 14):
        acts = np.full(5, a)
        unsafe = is_unsafe(phys.physiology(state, params), acts)
        nxt = phys.step_latent(state, params, acts)
        hz, dc = phys.death_hazard(nxt, params), phys.discharge_prob(nxt, params)
        want = np.where(unsafe, rc.unsafe, rc.step) + hz * rc.death + (1 - hz) * dc * rc.discharge
        assert q[:, a] == pytest.approx(want)


def test_regret_is_zero_for_the_planner_and_positive_for_random_actions():
    params, state, demo = _admissions()
    greedy = rollout(PlannerGreedy(), params, state, demo, np.random.default_rng(1), record=True)
    g = ev.planner_regret(greedy, params, gamma=0.99)
    assert g["mean"] == pytest.approx(0.0, abs=1e-12) and g["epsilon_optimal"] == 1.0
    assert g["planner_agreement"] == 1.0 and g["actions"] == int(greedy.in_icu.sum())
    rnd = rollout(RandomPolicy(), params, state, demo, np.random.default_rng(1), record=True)
    r = ev.planner_regret(rnd, params, gamma=0.99)
    assert r["mean"] > 0.01 and r["epsilon_optimal"] < 1.0 and r["p90"] >= r["median"] >= 0
    per_episode, blocks = r["_episode"]
    assert per_episode.sum() / blocks.sum() == pytest.approx(r["mean"])
