import pytest
import torch

from cds.rl.config import PRESETS, LearnerConfig, NetworkConfig
from cds.rl.networks import (
    AttentionQNetwork,
    ConvQNetwork,
    ConvTrunk,
    FeatureTokenAttention,
    MLPQNetwork,
    attention_rollout,
    build_network,
    feature_attention,
    feature_rollout,
)


def small_attention(n_layers=2, norm="pre", n_features=5, n_actions=3):
    cfg = NetworkConfig(d_model=16, n_heads=4, d_k=8, n_layers=n_layers, d_ff=32, norm=norm, fc_hidden=(16,))
    return build_network(cfg, n_features, n_actions)


@pytest.mark.parametrize("norm", ["pre", "post"])
@pytest.mark.parametrize("n_layers", [1, 2])
def test_attention_shapes_and_normalisation(norm, n_layers):
    torch.manual_seed(0)
    net = small_attention(n_layers, norm)
    assert isinstance(net, AttentionQNetwork)
    x = torch.randn(6, 5)
    q, attn = net(x, return_attention=True)
    assert q.shape == (6, 3)
    assert attn.shape == (6, n_layers, 4, 6, 6)  # (B, layers, heads, T, T), T = F + 1
    torch.testing.assert_close(attn.sum(-1), torch.ones(6, n_layers, 4, 6))
    assert torch.equal(net.encoder.last_attention, attn)
    fa = feature_attention(attn)
    assert fa.shape == (6, 5) and (fa >= 0).all()
    torch.testing.assert_close(fa.sum(-1), torch.ones(6))
    roll = attention_rollout(attn)
    assert roll.shape == (6, 6, 6)
    torch.testing.assert_close(roll.sum(-1), torch.ones(6, 6))
    torch.testing.assert_close(feature_rollout(attn).sum(-1), torch.ones(6))


def test_feature_attention_by_hand():
    # one layer, two heads, T = 3 (CLS + 2 features): CLS rows (.2, .3, .5) and (.4, .4, .2)
    attn = torch.zeros(1, 1, 2, 3, 3)
    attn[0, 0, 0, 0] = torch.tensor([0.2, 0.3, 0.5])
    attn[0, 0, 1, 0] = torch.tensor([0.4, 0.4, 0.2])
    # head mean over the features: (.35, .35) -> renormalised (.5, .5)
    torch.testing.assert_close(feature_attention(attn), torch.tensor([[0.5, 0.5]]))


def test_rollout_of_one_layer_without_residual_is_the_head_mean():
    attn = torch.softmax(torch.randn(2, 1, 3, 4, 4), dim=-1)
    torch.testing.assert_close(attention_rollout(attn, residual=False), attn[:, 0].mean(1))


@pytest.mark.parametrize("norm", ["pre", "post"])
@pytest.mark.parametrize("n_layers", [1, 2])
def test_cheap_forward_equals_the_explicit_one(norm, n_layers):
    """record_attention=False takes shortcuts (CLS-only last block, closed form for one
    post-LN block); outputs and gradients must match the explicit layer-by-layer path."""
    torch.manual_seed(1)
    net = small_attention(n_layers, norm)
    x = torch.randn(7, 5)
    q_full = net(x)
    g_full = torch.autograd.grad(q_full.square().sum(), [p for p in net.parameters()], allow_unused=True)
    net.encoder.record_attention = False
    q_fast = net(x)
    g_fast = torch.autograd.grad(q_fast.square().sum(), [p for p in net.parameters()], allow_unused=True)
    assert net.encoder.last_attention is None
    torch.testing.assert_close(q_fast, q_full, atol=1e-5, rtol=1e-5)
    for (name, p), a, b in zip(net.named_parameters(), g_full, g_fast):
        # (the key bias only shifts every score of a head by one constant: its gradient is 0)
        a = torch.zeros_like(p) if a is None else a
        b = torch.zeros_like(p) if b is None else b
        torch.testing.assert_close(b, a, atol=1e-4, rtol=1e-4, msg=name)
    _, attn = net(x, return_attention=True)  # return_attention always takes the explicit path
    assert attn.shape[-1] == 6


def test_no_multihead_attention_module_is_used():
    net = small_attention()
    assert not any(isinstance(m, torch.nn.MultiheadAttention) for m in net.modules())
    names = {n for n, _ in net.named_modules()}
    assert {
        "encoder.blocks.0.attn.q",
        "encoder.blocks.0.attn.k",
        "encoder.blocks.0.attn.v",
        "encoder.blocks.0.attn.o",
    } <= names
    blk = net.encoder.blocks[0].attn
    assert blk.q.weight.shape == (4 * 8, 16) and blk.o.weight.shape == (16, 4 * 8)  # W^O: h d_k -> d


def test_mlp_and_head_layout():
    cfg = LearnerConfig(algo="ddqn", network=NetworkConfig(fc_hidden=(64, 32), dropout=0.3))
    net = build_network(cfg, 10, 4)
    assert isinstance(net, MLPQNetwork)
    kinds = [type(m).__name__ for m in net.head.layers]
    assert kinds == ["Linear", "ReLU", "Dropout", "Linear", "ReLU", "Dropout", "Linear"]
    assert net(torch.randn(3, 10)).shape == (3, 4)
    with pytest.raises(ValueError, match="no attention"):
        net(torch.randn(3, 10), return_attention=True)


def test_paper_preset_network():
    net = build_network(PRESETS["paper"], 32, 15)
    enc = net.encoder
    assert enc.d_model == 128 and enc.blocks[0].attn.n_heads == 12 and enc.blocks[0].attn.d_k == 64
    widths = [m.out_features for m in net.head.layers if isinstance(m, torch.nn.Linear)]
    assert widths == [2048, 1024, 512, 256, 15]
    assert [m.p for m in net.head.layers if isinstance(m, torch.nn.Dropout)] == [0.3] * 4


def test_conv_trunk_on_a_tiny_image_batch():
    trunk = ConvTrunk(3)
    convs = [m for m in trunk.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [512, 256, 128, 64, 32, 16]
    assert all(c.kernel_size == (3, 3) for c in convs)
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in trunk.modules()) == 6
    assert trunk(torch.randn(2, 3, 8, 8)).shape == (2, 16)
    cfg = LearnerConfig(network=NetworkConfig(encoder="conv", fc_hidden=(8,)))
    net = build_network(cfg, 3, 5)
    assert isinstance(net, ConvQNetwork)
    assert net(torch.randn(2, 3, 8, 8)).shape == (2, 5)


def test_build_network_follows_algo():
    assert isinstance(build_network(LearnerConfig(algo="hybrid"), 4, 2), AttentionQNetwork)
    assert isinstance(build_network(LearnerConfig(algo="dqn"), 4, 2), MLPQNetwork)
    assert isinstance(build_network(NetworkConfig(), 4, 2), AttentionQNetwork)
    assert isinstance(FeatureTokenAttention(4), FeatureTokenAttention)
