"""Each target/weight function on a batch worked out by hand."""

import math

import numpy as np
import pytest
import torch

from cds.rl.targets import (
    ERR_EMPTY_MASK,
    bcq_mask,
    cql_penalty,
    double_dqn_target,
    dqn_target,
    per_importance_weights,
    td_terms,
)

# 3 transitions, 2 actions, gamma = 0.5 (exact in binary)
R = torch.tensor([1.0, 0.5, -1.0])
TERM = torch.tensor([0.0, 0.0, 1.0])
Q_NEXT_ONLINE = torch.tensor([[1.0, 3.0], [2.0, 0.0], [5.0, 4.0]])  # argmax: 1, 0, 0
Q_NEXT_TARGET = torch.tensor([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])


def test_double_dqn_target_by_hand():
    # row 0: 1 + 0.5 * Qt[0, 1] = 1 + 10 = 11
    # row 1: 0.5 + 0.5 * Qt[1, 0] = 0.5 + 15 = 15.5   (online picks a'=0, target values it 30)
    # row 2: terminal -> -1
    y = double_dqn_target(R, TERM, Q_NEXT_ONLINE, Q_NEXT_TARGET, 0.5)
    assert torch.equal(y, torch.tensor([11.0, 15.5, -1.0]))


def test_dqn_target_by_hand():
    # max over the target net: row 1 takes 40 instead of 30
    y = dqn_target(R, TERM, Q_NEXT_ONLINE, Q_NEXT_TARGET, 0.5)
    assert torch.equal(y, torch.tensor([11.0, 20.5, -1.0]))


def test_dqn_and_double_dqn_differ_exactly_where_online_and_target_disagree():
    ddqn = double_dqn_target(R, TERM, Q_NEXT_ONLINE, Q_NEXT_TARGET, 0.5)
    dqn = dqn_target(R, TERM, None, Q_NEXT_TARGET, 0.5)
    assert (dqn >= ddqn).all()  # max over the target is an upper bound (overestimation)
    assert torch.equal(dqn != ddqn, torch.tensor([False, True, False]))
    assert float(dqn[1] - ddqn[1]) == 0.5 * (40.0 - 30.0)


def test_mask_restricts_the_argmax():
    mask = torch.tensor([[True, False], [True, True], [False, True]])
    # row 0 is forced to a'=0: 1 + 0.5 * 10 = 6; row 2 terminal anyway
    y = double_dqn_target(R, TERM, Q_NEXT_ONLINE, Q_NEXT_TARGET, 0.5, mask=mask)
    assert torch.equal(y, torch.tensor([6.0, 15.5, -1.0]))
    y = dqn_target(
        R, TERM, None, Q_NEXT_TARGET, 0.5, mask=torch.tensor([[True, False], [True, False], [True, True]])
    )
    assert torch.equal(y, torch.tensor([6.0, 15.5, -1.0]))


def test_mask_without_any_allowed_action_is_an_error():
    mask = torch.tensor([[True, False], [False, False], [False, False]])
    with pytest.raises(ValueError) as e:
        double_dqn_target(R, TERM, Q_NEXT_ONLINE, Q_NEXT_TARGET, 0.5, mask=mask)
    assert str(e.value) == ERR_EMPTY_MASK.format(n=2, row=1)


def test_per_importance_weights_by_hand():
    # p = (1, 2, 4), total 8, n = 4, beta = 0.5: n P = (0.5, 1, 2), w = (sqrt 2, 1, 1/sqrt 2) / sqrt 2
    w = per_importance_weights(np.array([1.0, 2.0, 4.0]), 8.0, 4, 0.5)
    np.testing.assert_allclose(w, [1.0, 1 / math.sqrt(2), 0.5], rtol=1e-6)
    assert w.dtype == np.float32
    # beta = 0: no correction; beta = 1: w proportional to 1 / p
    np.testing.assert_allclose(per_importance_weights(np.array([1.0, 2.0, 4.0, 1.0]), 8.0, 4, 0.0), 1.0)
    np.testing.assert_allclose(
        per_importance_weights(np.array([1.0, 2.0, 4.0, 1.0]), 8.0, 4, 1.0), [1.0, 0.5, 0.25, 1.0]
    )


def test_cql_penalty_by_hand():
    # row 0: Q = (0, 0), a = 1: logsumexp = ln 2, minus 0
    # row 1: Q = (ln 3, 0), a = 0: ln(3 + 1) - ln 3 = ln(4/3)
    q = torch.tensor([[0.0, 0.0], [math.log(3.0), 0.0]], dtype=torch.float64)
    pen = cql_penalty(q, torch.tensor([1, 0]))
    assert float(pen) == pytest.approx((math.log(2.0) + math.log(4.0 / 3.0)) / 2, abs=1e-12)


def test_cql_penalty_is_zero_only_for_a_dominant_data_action():
    q = torch.tensor([[100.0, 0.0, 0.0]])
    assert float(cql_penalty(q, torch.tensor([0]))) == pytest.approx(0.0, abs=1e-6)
    assert float(cql_penalty(q, torch.tensor([1]))) == pytest.approx(100.0, abs=1e-4)


def test_bcq_mask_by_hand():
    probs = np.array([[0.5, 0.3, 0.2], [0.1, 0.1, 0.8]])
    # ratios to the row max: (1, 0.6, 0.4) and (0.125, 0.125, 1)
    expected = np.array([[True, True, False], [False, False, True]])
    assert np.array_equal(bcq_mask(probs, 0.5), expected)
    assert torch.equal(bcq_mask(torch.tensor(probs), 0.5), torch.tensor(expected))
    assert np.array_equal(bcq_mask(probs, 0.6), [[True, True, False], [False, False, True]])  # 0.3/0.5 >= 0.6
    assert bcq_mask(probs, 0.0).all()  # threshold 0: unconstrained
    assert np.array_equal(bcq_mask(probs, 1.0), [[True, False, False], [False, False, True]])  # greedy BC


def test_td_terms_by_hand():
    # Q(s, .) rows and the logged actions: Q(s_i, a_i) = 4, 1, -2
    q_all = torch.tensor([[2.0, 4.0], [1.0, 3.0], [0.0, -2.0]], requires_grad=True)
    a = torch.tensor([1, 0, 1])
    # double target y = 11, 15.5, -1 (test_double_dqn_target_by_hand): delta = 7, 14.5, 1
    t = td_terms(q_all, a, R, TERM, Q_NEXT_TARGET, 0.5, q_next_online=Q_NEXT_ONLINE)
    assert torch.equal(t.target, torch.tensor([11.0, 15.5, -1.0]))
    assert torch.equal(t.q_taken.detach(), torch.tensor([4.0, 1.0, -2.0]))
    assert torch.equal(t.error.detach(), torch.tensor([7.0, 14.5, 1.0]))
    assert float(t.loss) == (49.0 + 210.25 + 1.0) / 3  # 86.75, exact
    # the gradient reaches Q(s_i, a_i) only: dL/dQ(s_i, a_i) = -2 delta_i / B; y carries none
    t.loss.backward()
    assert torch.allclose(q_all.grad, torch.tensor([[0.0, -14.0], [-29.0, 0.0], [0.0, -2.0]]) / 3)
    # without q_next_online: the DQN target (y = 11, 20.5, -1); weights scale each squared error
    t = td_terms(q_all.detach(), a, R, TERM, Q_NEXT_TARGET, 0.5, weights=torch.tensor([1.0, 0.5, 2.0]))
    assert torch.equal(t.error, torch.tensor([7.0, 19.5, 1.0]))
    assert float(t.loss) == pytest.approx((49.0 + 0.5 * 380.25 + 2.0) / 3, rel=1e-7)
