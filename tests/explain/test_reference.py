import numpy as np
import torch

from cds.explain.reference import ReferenceAttribution, gauss_legendre
from cds.rl.networks import MLPQNetwork

from .test_lrp import _net, _states


def test_gauss_legendre_integrates_polynomials_exactly():
    t, w = gauss_legendre(4)  # exact up to degree 7 on [0, 1]
    assert np.isclose((w * t**7).sum(), 1 / 8) and np.isclose(w.sum(), 1.0)


def test_reference_attribution_of_a_linear_network_is_the_difference_times_the_weight():
    torch.manual_seed(0)
    net = MLPQNetwork(6, (), 4).double().eval()  # Q = W x + b
    W = net.head.layers[0].weight.detach().numpy()
    ref = np.linspace(-1, 1, 6)
    x = np.random.default_rng(0).normal(size=(5, 6))
    x[:, 4:] = np.eye(2)[[0, 1, 0, 1, 1]]  # the last two columns: one-hot attributes, kept from the state
    ig = ReferenceAttribution(net, ref, n_clinical=4, steps=2)
    a, b = np.array([0, 1, 2, 3, 0]), np.array([1, 0, 3, 2, 2])
    r = ig(x, a, b)
    want = (x - ig.references(x)) * (W[a] - W[b])
    np.testing.assert_allclose(r.relevance, want, atol=1e-12)
    assert np.abs(r.relevance[:, 4:]).max() == 0  # the attributes are the state's own: no relevance
    np.testing.assert_allclose(r.unattributed, 0, atol=1e-12)


def test_reference_attribution_is_complete_up_to_quadrature():
    """On an attention network with biases and a [CLS] token: the relevance sums to
    m(x) - m(reference); the quadrature error shrinks with the number of nodes."""
    net = _net("post", 2)
    x = _states().numpy()
    ref = np.zeros(x.shape[1])
    a, b = np.zeros(len(x), int), np.ones(len(x), int)
    err = {}
    for steps in (4, 64):
        r = ReferenceAttribution(net, ref, n_clinical=x.shape[1], steps=steps)(x, a, b)
        with torch.no_grad():
            q = net(torch.from_numpy(np.vstack([x, ref[None]])).double()).numpy()
        np.testing.assert_allclose(r.target, (q[:-1, 0] - q[:-1, 1]) - (q[-1, 0] - q[-1, 1]), atol=1e-12)
        err[steps] = np.median(np.abs(r.unattributed_share))
    assert err[64] < 0.01 and err[64] < err[4] / 3  # ReLU kinks: the error falls slower than for smooth paths
