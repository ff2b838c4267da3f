"""The bias bound of FQE from its held-out Bellman residual (cds/evaluate/fqe_bias.py): worked examples."""

import numpy as np
import pytest

from cds.evaluate import fqe_bias as fb
from cds.evaluate import fqe_linear as fl

GAMMA = 0.9


def test_residuals_worked_example():
    # delta = Q(s, a) - r - gamma (1 - end) V(s'): 2 - 1 - 0.9 * 1 = 0.1; the last row ends: 0.5 - (-1) = 1.5
    d = fb.residuals([2.0, 0.5], [1.0, -1.0], [1.0, 0.0], [1.0, 7.0], gamma=GAMMA)
    assert d == pytest.approx([0.1, 1.5])
    with pytest.raises(ValueError, match="^fqe_bias: reward has 1 entries, expected 2$"):
        fb.residuals([2.0, 0.5], [1.0], [1.0, 0.0], [1.0, 7.0], gamma=GAMMA)


def test_occupancy_worked_example():
    # episode 0: two steps, pi = (1, 0) then (0.5, 0.5); episode 1: one step, pi = (0, 1)
    probs = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]])
    w = fb.occupancy(probs, np.array([0, 0, 1]), np.array([0, 1, 0]), gamma=GAMMA)
    # action 0: (1 + 0.9 * 0.5 + 0) / 2 = 0.725; action 1: (0 + 0.9 * 0.5 + 1) / 2 = 0.725
    assert w == pytest.approx([0.725, 0.725])
    assert w.sum() == pytest.approx((1 + 0.9 + 1) / 2)  # the discounted mean episode length


def test_bias_bound_worked_example():
    # one action, w = 2; residuals 1, 1 (patient a) and 4 (patient b): eps = 2, bias = 4
    # c = w / n = 2/3; centred c (delta - 2) = -2/3, -2/3, 4/3: per patient -4/3 and 4/3
    # se = sqrt(k / (k - 1) * (16/9 + 16/9)) = sqrt(2 * 32 / 9) = 8/3
    b = fb.bias_bound([1.0, 1.0, 4.0], np.array([0, 0, 0]), np.array([5, 5, 9]), np.array([2.0]), worst=6.0,
                      min_patients=2)
    assert b["bias"] == pytest.approx(4.0) and b["se"] == pytest.approx(8 / 3)
    assert b["unobserved"] == 0.0 and b["worst_part"] == 0.0 and b["patients"] == [2]
    # a second action the policy takes for 0.5 discounted steps, never logged: charged worst = 6 each
    b2 = fb.bias_bound([1.0, 1.0, 4.0], np.array([0, 0, 0]), np.array([5, 5, 9]), np.array([2.0, 0.5]), worst=6.0,
                       min_patients=2)
    assert b2["bias"] == pytest.approx(4.0) and b2["se"] == pytest.approx(8 / 3)
    assert b2["unobserved"] == 0.5 and b2["worst_part"] == pytest.approx(3.0)
    # kappa (|bias| + 1.96 se) + worst part; widen adds it on both sides and clips to [low, high]
    h = fb.half_width(b2, kappa=0.5)
    assert h == pytest.approx(0.5 * (4.0 + fb.Z_TWO_SIDED * 8 / 3) + 3.0)
    assert fb.widen([0.0, 1.0], b2, kappa=0.5, low=-100.0, high=5.0) == pytest.approx([-h, 5.0])
    # fewer held-out patients than min_patients: the action counts as unobserved
    b3 = fb.bias_bound([1.0, 1.0, 4.0], np.array([0, 0, 0]), np.array([5, 5, 9]), np.array([2.0]), worst=6.0,
                       min_patients=3)
    assert b3["bias"] == 0.0 and b3["unobserved"] == 2.0 and b3["worst_part"] == pytest.approx(12.0)


def _bandit(n0: int, n1: int) -> fl.FqeData:
    """One-step episodes from a single state (features [1]): action 0 pays 0, action 1 pays 1."""
    a = np.r_[np.zeros(n0, int), np.ones(n1, int)]
    x = np.ones((len(a), 1))
    return fl.FqeData(x, a, a.astype(float), np.zeros(len(a)), x, 2)


def test_the_bias_of_a_shrunk_fqe_is_its_held_out_residual_on_a_bandit():
    """A one-step MDP whose truth is known: the policy 'always 1' is worth 1. The action-specific ridge
    shrinks Q(1), seen on 10 of 100 patients, towards Q(0): FQE is biased, its refits agree on the wrong
    value, and the held-out residual recovers the bias exactly (one state, one step: eps is a constant)."""
    train, held = _bandit(90, 10), _bandit(45, 15)
    always_1 = np.tile([0.0, 1.0], (100, 1))
    ridge = 20.0
    rng = np.random.default_rng(0)
    w, _ = fl.patient_weights(np.arange(100), 200, rng)
    theta = fl.fit(train, always_1, gamma=GAMMA, weights=w, ridge=ridge)
    q1 = theta[:, 1, 0]  # Q-hat(s, 1) of each refit = V-hat of the policy
    # one step, no continuation: LSTD is ridge regression, min sum_i (t0 + d_{a_i} - r_i)^2 + 20 (d0^2 + d1^2)
    # (+ 1e-3 t0^2); its normal equations, with n0 = 90, n1 = 10 and sum r = 10:
    M = np.array([[100.0, 90.0, 10.0], [90.0, 110.0, 0.0], [10.0, 0.0, 30.0]])
    M[0, 0] += fl.DEFAULT_RIDGE_SHARED
    t0, d0, d1 = np.linalg.solve(M, [10.0, 0.0, 10.0])
    assert q1[0] == pytest.approx(t0 + d1)
    # t0 = (20/3) / (100 - 8100/110 - 10/3) = 0.2895, d1 = (10 - 10 t0) / 30 = 0.2368: Q(1) = 0.526, truth 1
    assert q1[0] == pytest.approx(0.5263, abs=1e-3)
    fit_ci = [float(np.percentile(q1[1:], 2.5)), float(np.percentile(q1[1:], 97.5))]
    assert not fit_ci[0] <= 1.0 <= fit_ci[1]  # the refits carry variance, not the bias
    q_held = fl.q_values(theta[:1], held.x)[0]
    delta = fb.residuals(q_held[np.arange(len(held.action)), held.action], held.reward, held.cont,
                         np.zeros(len(held.action)), gamma=GAMMA)
    occ = fb.occupancy(np.tile([0.0, 1.0], (60, 1)), np.arange(60), np.zeros(60), gamma=GAMMA)
    assert occ == pytest.approx([0.0, 1.0])
    b = fb.bias_bound(delta, held.action, np.arange(60), occ, worst=1.0)
    assert b["bias"] == pytest.approx(q1[0] - 1.0)  # V-hat - V, by the simulation lemma
    assert b["se"] == pytest.approx(0.0, abs=1e-12)  # every residual of action 1 is the same
    ci = fb.widen(fit_ci, b, kappa=1.0, low=0.0, high=1.0)
    assert ci[0] <= 1.0 <= ci[1]
