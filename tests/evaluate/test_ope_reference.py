"""The importance-sampling and doubly robust estimators against scope-rl's (a test-only reference)."""

import numpy as np
import pytest

from cds.evaluate.ope import doubly_robust, pdwis, wis

scope = pytest.importorskip("scope_rl.ope.discrete")

T, N, A, GAMMA = 4, 30, 3, 0.9


def _data(seed: int):
    rng = np.random.default_rng(seed)
    pi_b_dist = rng.dirichlet(np.ones(A), N * T)
    action = np.array([rng.choice(A, p=p) for p in pi_b_dist])
    pi_e_dist = rng.dirichlet(np.ones(A), N * T)
    reward = rng.normal(size=N * T)
    q = rng.normal(size=(N * T, A))
    rows = np.arange(N * T)
    return {"stay": np.repeat(np.arange(N), T), "action": action, "reward": reward, "pi_b": pi_b_dist[rows, action],
            "pi_e_dist": pi_e_dist, "pi_e": pi_e_dist[rows, action], "q": q}


def _ref(cls, d, **extra):
    return cls().estimate_policy_value(step_per_trajectory=T, action=d["action"], reward=d["reward"],
                                       pscore=d["pi_b"], evaluation_policy_action_dist=d["pi_e_dist"],
                                       gamma=GAMMA, **extra)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_scope_rl(seed):
    d = _data(seed)
    q_logged = d["q"][np.arange(N * T), d["action"]]
    v = (d["q"] * d["pi_e_dist"]).sum(axis=1)
    qa = {"state_action_value_prediction": d["q"]}
    assert wis(d["stay"], d["reward"], d["pi_e"], d["pi_b"], gamma=GAMMA)["wis"] == pytest.approx(
        _ref(scope.SelfNormalizedTIS, d), rel=1e-6)
    assert pdwis(d["stay"], d["reward"], d["pi_e"], d["pi_b"], gamma=GAMMA) == pytest.approx(
        _ref(scope.SelfNormalizedPDIS, d), rel=1e-6)
    for weighted, cls in ((True, scope.SelfNormalizedDR), (False, scope.DoublyRobust)):
        ours = doubly_robust(d["stay"], d["reward"], d["pi_e"], d["pi_b"], q_logged, v, gamma=GAMMA, weighted=weighted)
        assert ours["dr"] == pytest.approx(_ref(cls, d, **qa), rel=1e-6)
