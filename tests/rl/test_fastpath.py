"""The hand-derived gradient (fastpath.py) against autograd."""

import copy

import pytest
import torch

from cds.rl import Learner, LearnerConfig, NetworkConfig
from cds.rl.fastpath import HybridKernel, supports
from cds.rl.learner import _flatten_parameters
from cds.rl.networks import build_network


@pytest.mark.parametrize(
    "cfg",
    [
        NetworkConfig(),
        NetworkConfig(d_model=16, n_heads=3, d_k=5, d_ff=7, fc_hidden=(9, 6)),
        NetworkConfig(d_model=8, n_heads=1, d_k=8, d_ff=8, fc_hidden=()),
    ],
)
def test_kernel_gradients_match_autograd(cfg):
    torch.manual_seed(0)
    net = build_network(cfg, 6, 4)
    _, flat_grad = _flatten_parameters(net)
    x = torch.randn(10, 6)
    dq = torch.randn(7, 4)  # dL/dQ for the first 7 rows only (the s' half carries none)
    net.encoder.record_attention = False
    q = net(x)
    expected = torch.autograd.grad((q[:7] * dq).sum(), list(net.parameters()), allow_unused=True)
    kernel = HybridKernel(net)
    with torch.no_grad():
        q_kernel, cache = kernel.forward(x, keep=7)
        flat_grad.fill_(123.0)  # the kernel must overwrite every gradient
        kernel.backward(cache, dq)
    torch.testing.assert_close(q_kernel, q, rtol=0, atol=0)
    for (name, p), e in zip(net.named_parameters(), expected):
        e = torch.zeros_like(p) if e is None else e  # (the key bias has no effect on the output)
        torch.testing.assert_close(p.grad, e, rtol=1e-4, atol=1e-5, msg=name)


def test_supported_shapes():
    assert supports(build_network(NetworkConfig(), 4, 2))
    assert not supports(build_network(NetworkConfig(norm="pre"), 4, 2))
    assert not supports(build_network(NetworkConfig(n_layers=2), 4, 2))
    assert not supports(build_network(NetworkConfig(dropout=0.1), 4, 2))
    assert not supports(build_network(LearnerConfig(algo="ddqn"), 4, 2))
    with pytest.raises(ValueError, match="unsupported network"):
        HybridKernel(build_network(NetworkConfig(norm="pre"), 4, 2))
    with pytest.raises(ValueError, match="gradient buffers"):
        HybridKernel(build_network(NetworkConfig(), 4, 2))


@pytest.mark.parametrize("changes", [{}, {"cql_alpha": 0.3}, {"algo": "hybrid", "bcq_threshold": 0.2}])
def test_learner_steps_with_the_kernel_equal_autograd_steps(changes):
    cfg = LearnerConfig(network=NetworkConfig(d_model=8, n_heads=2, d_k=4, d_ff=16, fc_hidden=(16,)), lr=1e-3,
                        **changes)  # fmt: skip
    fast = Learner(cfg, 5, 3)
    slow = Learner(cfg, 5, 3)
    assert fast._kernel is not None
    slow._kernel = None  # force the autograd path
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        b = (torch.randn(16, 5, generator=g), torch.randint(0, 3, (16,), generator=g), torch.randn(16, generator=g),
             torch.randn(16, 5, generator=g), (torch.rand(16, generator=g) < 0.2).float(), torch.rand(16, generator=g))  # fmt: skip
        out_fast, out_slow = fast.update(*b), slow.update(*copy.deepcopy(b))
        assert out_fast["loss"] == pytest.approx(out_slow["loss"], rel=1e-5)
        torch.testing.assert_close(torch.from_numpy(out_fast["td_abs"]), torch.from_numpy(out_slow["td_abs"]),
                                   rtol=1e-4, atol=1e-6)  # fmt: skip
    for (name, a), (_, b) in zip(fast.tensors().items(), slow.tensors().items()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)
