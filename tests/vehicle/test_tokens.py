"""Vehicle tokens (NetworkConfig.token_size / query) in the shared network and LRP."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cds.explain.lrp import LRPNet, lrp_epsilon, zero_biases
from cds.rl import fastpath
from cds.rl.config import LearnerConfig, NetworkConfig
from cds.rl.learner import Learner
from cds.rl.networks import build_network, feature_attention, feature_rollout
from tests.explain.test_lrp import _EpsGate

QUERIES = [("first", 1), ("cls", 1), ("first", 2)]


def _net(query="first", layers=1, norm="post", dtype=torch.float64, seed=0):
    torch.manual_seed(seed)
    cfg = NetworkConfig(token_size=5, query=query, n_layers=layers, norm=norm, d_model=16, n_heads=2, d_k=8,
                        d_ff=24, fc_hidden=(32, 16))
    net = build_network(cfg, 25, 5).eval().to(dtype)
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith("bias"):
                p.normal_(0.0, 0.3)
    return net


def _x(n=12, dtype=torch.float64, seed=1):
    return torch.randn(n, 25, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def test_a_token_is_one_vehicle_by_hand():
    net = _net()
    enc = net.encoder
    x = _x(2)
    e = enc.tokens(x)
    assert e.shape == (2, 5, 16) and enc.n_prefix == 0 and enc.cls is None
    w, b = enc.feature_weight, enc.feature_bias  # (25, d), (5, d)
    want = b[3] + sum(x[:, 15 + i, None] * w[15 + i] for i in range(5))  # vehicle 3 = features 15..19
    torch.testing.assert_close(e[:, 3], want)
    with_cls = _net("cls").encoder
    assert with_cls.tokens(x).shape == (2, 6, 16) and with_cls.n_prefix == 1


def test_default_config_keeps_scalar_tokens():
    cfg = NetworkConfig()
    assert cfg.token_size == 1 and cfg.query == "cls"
    enc = build_network(cfg, 7, 3).encoder
    assert enc.scalar_tokens and enc.feature_bias.shape == (7, cfg.d_model) and enc.cls is not None
    with pytest.raises(ValueError, match="do not split into tokens of 5"):
        build_network(NetworkConfig(token_size=5), 7, 3)


@pytest.mark.parametrize("query,layers", QUERIES)
def test_fast_forward_equals_explicit_forward(query, layers):
    net = _net(query, layers, dtype=torch.float32)
    x = _x(dtype=torch.float32)
    with torch.no_grad():
        q_full, attn = net(x, return_attention=True)
        net.encoder.record_attention = False
        q_fast = net(x)
    torch.testing.assert_close(q_fast, q_full)
    assert attn.shape == (12, layers, 2, 5 + net.encoder.n_prefix, 5 + net.encoder.n_prefix)


def test_the_learner_does_not_use_the_scalar_token_kernel():
    cfg = LearnerConfig(network=NetworkConfig(token_size=5, query="first", d_model=16, n_heads=2, d_k=8))
    learner = Learner(cfg, 25, 5)
    assert fastpath.supports(learner.online) and learner._kernel is None  # autograd, not the kernel
    x = np.random.default_rng(0).normal(size=(8, 25)).astype(np.float32)
    before = learner.q_values(x)
    out = learner.update(x, np.arange(8) % 5, np.ones(8), x, np.zeros(8), np.ones(8))
    assert np.isfinite(out["loss"]) and not np.allclose(learner.q_values(x), before)


def _reference(net, x, actions, eps=1e-6):
    """Autograd on the explicit forward with softmax and the LayerNorm scale detached and an
    epsilon gate after every linear map (grouped token embedding included)."""
    gate = lambda z: _EpsGate.apply(z, eps)  # noqa: E731
    lin = lambda m, h: gate(F.linear(h, m.weight, m.bias))  # noqa: E731

    def ln(m, h):
        if isinstance(m, torch.nn.Identity):
            return h
        c = h - h.mean(-1, keepdim=True)
        return c / (c.pow(2).mean(-1, keepdim=True) + m.eps).sqrt().detach() * m.weight + m.bias

    def mha(att, h):
        B, T, _ = h.shape
        q = lin(att.q, h).view(B, T, att.n_heads, att.d_k).transpose(1, 2)
        k = lin(att.k, h).view(B, T, att.n_heads, att.d_k).transpose(1, 2)
        v = lin(att.v, h).view(B, T, att.n_heads, att.d_k).transpose(1, 2)
        p = torch.softmax(q @ k.transpose(-2, -1) * att.scale, dim=-1).detach()
        return lin(att.o, (p @ v).transpose(1, 2).reshape(B, T, -1))

    x = x.clone().requires_grad_(True)
    enc = net.encoder
    h = gate(enc.tokens(x) if enc.cls is None else enc.tokens(x)[:, 1:])
    if enc.cls is not None:
        h = torch.cat([enc.cls.expand(len(x), 1, -1), h], dim=1)
    for blk in enc.blocks:
        ff = lambda u: lin(blk.ff2, torch.relu(lin(blk.ff1, u)))  # noqa: E731
        if blk.pre_ln:
            h = h + mha(blk.attn, ln(blk.ln1, h))
            h = h + ff(ln(blk.ln2, h))
        else:
            h = ln(blk.ln1, h + mha(blk.attn, h))
            h = ln(blk.ln2, h + ff(h))
    out = ln(enc.final_ln, h[:, 0])
    for layer in net.head.layers:
        out = lin(layer, out) if isinstance(layer, torch.nn.Linear) else torch.relu(out)
    onehot = torch.zeros_like(out).scatter_(1, torch.as_tensor(actions).view(-1, 1), 1.0)
    (g,) = torch.autograd.grad((out * onehot).sum(), x)
    return (x * g).detach().numpy()


@pytest.mark.parametrize("query,layers", QUERIES + [("first", 1)])
def test_lrp_over_vehicle_tokens_matches_the_autograd_reference(query, layers):
    net, x = _net(query, layers), _x()
    actions = np.arange(len(x)) % 5
    r = lrp_epsilon(net, x, actions)
    np.testing.assert_allclose(r.relevance, _reference(net, x, actions), rtol=1e-9, atol=1e-12)
    assert r.relevance.shape == (12, 25) and r.attention.shape == (12, 5)


@pytest.mark.parametrize("query,layers", QUERIES)
def test_attention_per_vehicle_matches_the_network(query, layers):
    net, x = _net(query, layers, dtype=torch.float32), _x(dtype=torch.float32)
    r = LRPNet(net)(x.numpy())
    with torch.no_grad():
        q, maps = net(x, return_attention=True)
    k = net.encoder.n_prefix
    want = feature_rollout(maps, n_prefix=k) if layers > 1 else feature_attention(maps, n_prefix=k)
    np.testing.assert_allclose(r.q_values, q.numpy(), atol=1e-5)
    np.testing.assert_allclose(r.attention, want.numpy(), atol=1e-6)
    np.testing.assert_allclose(r.attention.sum(axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("query,layers", QUERIES)
def test_conservation_over_vehicle_tokens_with_biases_zeroed(query, layers):
    net = zero_biases(_net(query, layers))
    r = LRPNet(net, eps=1e-12)(_x())
    np.testing.assert_allclose(r.relevance.sum(axis=1), r.target, rtol=1e-7, atol=1e-9)
    full = LRPNet(_net(query, layers))(_x())  # with biases: what they absorb is reported
    np.testing.assert_allclose(full.relevance.sum(axis=1) + full.bias_relevance, full.target, rtol=1e-12)


def test_numpy_and_torch_backends_agree_for_vehicle_tokens():
    lrp = LRPNet(_net(dtype=torch.float32))
    x = _x(40, dtype=torch.float32).numpy()
    a, b = lrp(x, backend="numpy"), lrp(x, backend="torch")
    np.testing.assert_allclose(a.relevance, b.relevance, atol=1e-5, rtol=1e-4)
    np.testing.assert_allclose(a.attention, b.attention, atol=1e-6)
