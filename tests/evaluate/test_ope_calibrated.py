"""Per-decision WIS, clipped WIS, the lower bounds, the refusal and the linear FQE, by hand."""

import numpy as np
import pytest

from cds.evaluate import fqe_linear as fl
from cds.evaluate.ope import (
    INSUFFICIENT,
    clipped_wis,
    empirical_bernstein_lower_bound,
    hcope_lower_bound,
    pdwis,
    per_step_ess,
    refuse,
)

from .test_ope_estimators import GAMMA, PDWIS, UNBALANCED, _episodes


def test_pdwis_by_hand():
    stay, r, pe, pb, _ = _episodes(UNBALANCED)
    assert pdwis(stay, r, pe, pb, gamma=GAMMA) == pytest.approx(PDWIS)


def test_per_step_ess_by_hand():
    # rho_0 = 1.8, 1.8, 0.2; rho_01 = 3.24, 0.36 and C keeps 0.2 after its one step
    stay, _, pe, pb, _ = _episodes(UNBALANCED)
    ess = per_step_ess(stay, np.log(pe) - np.log(pb))
    assert ess == pytest.approx([3.8**2 / (2 * 1.8**2 + 0.2**2), 3.8**2 / (3.24**2 + 0.36**2 + 0.2**2)])


def test_clipped_wis_by_hand():
    G, logw = np.array([1.0, 0.0, 0.0, 0.0]), np.log([4.0, 2.0, 1.0, 1.0])
    # Ionides' level: sqrt(4) * mean(w) = 2 * 2 = 4: nothing is clipped, plain WIS 4 / 8
    out = clipped_wis(G, logw)
    assert out["estimate"] == pytest.approx(0.5) and out["clipped"] == 0 and out["clip"] == 2.0
    # clip at 1 x the mean weight (2): w = 2, 2, 1, 1 -> 2 / 6; one episode clipped, 2 of 8 of the weight cut
    out = clipped_wis(G, logw + 50.0, clip=1.0)  # weights are scale-free
    assert out["estimate"] == pytest.approx(1 / 3)
    assert out["clipped"] == 1 and out["clipped_weight_share"] == pytest.approx(0.25)
    assert out["ess"] == pytest.approx(36 / 10) and out["clip_rule"] == "fixed"


def test_empirical_bernstein_by_hand():
    # mean 0.5, sample variance 1/3, ln(2 / 0.05) = 3.68888: 0.5 - sqrt(2/3 * 3.68888 / 4) - 7 * 3.68888 / 9
    assert empirical_bernstein_lower_bound(np.array([0, 1, 0, 1.0]), upper=1.0) == pytest.approx(-3.1532287400)
    assert empirical_bernstein_lower_bound(np.array([1.0]), upper=1.0) == float("-inf")


def test_hcope_bound_holds_on_policy():
    # on-policy (rho = 1): the bound on returns uniform on [0, 1] lies below their mean 0.5 in >= 95% of samples
    rng = np.random.default_rng(0)
    hits = [hcope_lower_bound(rng.random(200), np.zeros(200), g_low=0.0, g_high=1.0, clip=1.0) <= 0.5
            for _ in range(200)]
    assert np.mean(hits) >= 0.95
    # and it is not vacuous: with 2000 episodes it is within 0.1 of the mean
    g = rng.random(2000)
    assert 0.4 < hcope_lower_bound(g, np.zeros(2000), g_low=0.0, g_high=1.0, clip=1.0) < 0.5


def test_refusal_text():
    assert refuse(0.3, 1.94, threshold=50) == "insufficient overlap (ESS 1.9 < 50)"
    assert refuse(0.3, 51.0, threshold=50) == 0.3
    assert refuse(None, 1.0) is None
    assert INSUFFICIENT.format(ess=1.9, threshold=50) == "insufficient overlap (ESS 1.9 < 50)"


# A chain s0 -> s1 -> s2 -> end (one-hot features), r = 1 for action 0, 0 for action 1, gamma 0.9.
G9 = 0.9


def _chain(n_ep: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = np.tile(np.eye(3), (n_ep, 1))
    act = rng.integers(0, 2, 3 * n_ep)
    x_next = np.tile(np.roll(np.eye(3), -1, axis=0), (n_ep, 1))
    cont = np.tile([1.0, 1.0, 0.0], n_ep)
    data = fl.FqeData(x, act, (act == 0).astype(float), cont, x_next, 2)
    return data, np.repeat(np.arange(n_ep), 3)


def test_linear_fqe_is_exact_on_a_tabular_chain():
    data, _ = _chain(40)
    always0 = np.tile([1.0, 0.0], (len(data.x), 1))
    theta = fl.fit(data, always0, gamma=G9, ridge=1e-9)
    q = fl.q_values(theta, np.eye(3))[0]
    v = np.array([1 + G9 + G9**2, 1 + G9, 1.0])
    np.testing.assert_allclose(q[:, 0], v, atol=1e-6)
    np.testing.assert_allclose(q[:, 1], v - 1.0, atol=1e-6)
    # a stochastic target (1/2, 1/2): V(s2) = 0.5, V(s1) = 0.5 + 0.9 * 0.5, Q(s0, a) = r(a) + 0.9 V(s1)
    theta = fl.fit(data, np.full((len(data.x), 2), 0.5), gamma=G9, ridge=1e-9)
    q = fl.q_values(theta, np.eye(3))[0]
    np.testing.assert_allclose(q[0], [1 + G9 * 0.95, G9 * 0.95], atol=1e-6)


def test_patient_weights_refit_equals_duplicated_patients():
    # weight 2 on a patient is the fit on the data with that patient's rows twice
    data, patient = _chain(6, seed=1)
    data = fl.FqeData(data.x + 0.1 * np.random.default_rng(2).normal(size=data.x.shape), data.action,
                      data.reward, data.cont, data.x_next, 2)
    w = np.ones(len(patient))
    w[patient == 2] = 2.0
    target = np.tile([0.3, 0.7], (len(patient), 1))
    theta_w = fl.fit(data, target, gamma=G9, weights=w[None, :])[0]
    # the duplicated patient's rows first (the last row must end an episode)
    rows = np.r_[np.flatnonzero(patient == 2), np.arange(len(patient))]
    dup = fl.FqeData(data.x[rows], data.action[rows], data.reward[rows], data.cont[rows], data.x_next[rows], 2)
    theta_d = fl.fit(dup, target[rows], gamma=G9)[0]
    np.testing.assert_allclose(theta_w, theta_d, rtol=1e-9, atol=1e-12)


def test_patient_weights_resample_whole_patients():
    patient = np.array([5, 5, 7, 9, 9, 9])
    W, counts = fl.patient_weights(patient, 50, np.random.default_rng(0))
    assert W.shape == (51, 6) and (W[0] == 1).all()
    assert (counts.sum(axis=1) == 3).all()
    # a patient's rows share their weight
    assert (W[1:, 0] == W[1:, 1]).all() and (W[1:, 3] == W[1:, 5]).all()


def test_fqe_data_rejects_bad_shapes():
    with pytest.raises(ValueError) as exc:
        fl.FqeData(np.zeros((2, 1)), np.zeros(2, int), np.zeros(2), np.zeros(2), np.zeros((3, 1)), 2)
    assert str(exc.value) == fl.ERR_SHAPES.format(name="x_next", got=3, n=2)
    with pytest.raises(ValueError) as exc:
        fl.FqeData(np.zeros((2, 1)), np.zeros(2, int), np.zeros(2), np.ones(2), np.zeros((2, 1)), 2)
    assert str(exc.value) == fl.ERR_UNENDED
