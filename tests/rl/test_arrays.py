"""cds.rl.arrays: a model file's networks in numpy, loaded without torch.

The tensor list must be torch's for every kind of network; the numpy learner must compute the
same Q-values and behaviour probabilities as the torch learner; LRP on the numpy networks must
equal LRP on the torch networks; and a damaged file is refused with load_model's own message.
"""

import itertools
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from cds.errors import CdsLoadError
from cds.explain.lrp import LRPNet
from cds.rl import Learner, LearnerConfig, NetworkConfig, load_model, save_model
from cds.rl.arrays import ERR_CONV, ArrayLearner, expected_tensors, load_arrays
from cds.rl.learner import _tensors

SMALL = dict(d_model=8, n_heads=2, d_k=4, d_ff=16, fc_hidden=(16, 12))


def _configs():
    for enc, query, norm, dropout, bcq, token, layers in itertools.product(
        ("attention", "mlp"), ("cls", "first"), ("pre", "post"), (0.0, 0.1), (None, 0.3), (1, 2), (1, 2)
    ):
        if enc == "mlp" and (query, norm, token, layers) != ("cls", "pre", 1, 1):
            continue
        net = NetworkConfig(encoder=enc, query=query, norm=norm, dropout=dropout, token_size=token, n_layers=layers,
                            **SMALL)
        yield LearnerConfig(network=net, bcq_threshold=bcq)


def test_expected_tensors_are_torchs_state_dicts():
    n = 0
    for cfg in _configs():
        learner = Learner(cfg, 6, 4, for_training=False)
        got = {f"q.{k}": tuple(v.shape) for k, v in _tensors(learner.online)}
        if learner.bc is not None:
            got.update({f"bc.{k}": tuple(v.shape) for k, v in _tensors(learner.bc)})
        assert expected_tensors(cfg, 6, 4) == got, cfg
        n += 1
    assert n == 2 * 2 * 2 * 2 * 2 * 2 + 2 * 2  # every attention variant and the MLPs


@pytest.fixture(params=["attention-post", "attention-pre-2", "mlp"])
def saved(request, tmp_path):
    enc, norm, layers = {"attention-post": ("attention", "post", 1), "attention-pre-2": ("attention", "pre", 2),
                         "mlp": ("mlp", "pre", 1)}[request.param]
    cfg = LearnerConfig(network=NetworkConfig(encoder=enc, norm=norm, n_layers=layers, **SMALL), bcq_threshold=0.3,
                        seed=3)
    learner = Learner(cfg, 6, 4)
    with torch.no_grad():  # weights away from their initial values, biases included
        for p in learner.online.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return learner, save_model(tmp_path / "run", learner, {"features": list("abcdef")})


def test_the_numpy_learner_computes_what_the_torch_learner_does(saved):
    learner, path = saved
    arr, meta = load_arrays(path.parent)
    assert isinstance(arr, ArrayLearner) and meta == {"features": list("abcdef")}
    assert (arr.config, arr.n_features, arr.n_actions) == (learner.config, 6, 4)
    x = np.random.default_rng(0).normal(size=(300, 6)).astype(np.float32)
    np.testing.assert_allclose(arr.q_values(x), learner.q_values(x), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(arr.behaviour_probs(x), learner.behaviour_probs(x), rtol=1e-5, atol=1e-6)


def test_lrp_of_the_numpy_networks_equals_lrp_of_the_torch_networks(saved):
    learner, path = saved
    arr = load_arrays(path).learner
    x = np.random.default_rng(1).normal(size=(12, 6)).astype(np.float32)
    for rule in ("constant", "attnlrp"):
        a = LRPNet(arr.online, attention_rule=rule)
        t = LRPNet(load_model(path).learner.online, attention_rule=rule)
        fa, ft = a.forward(x), t.forward(x, backend="numpy")
        acts = fa.q_values.argmax(axis=1)
        ra, rt = a.relevance(fa, acts, account=True), t.relevance(ft, acts, account=True)
        np.testing.assert_array_equal(ra.relevance, rt.relevance)  # the same float32 weights, the same numpy ops
        np.testing.assert_array_equal(ra.absorbed, rt.absorbed)
        np.testing.assert_allclose(ra.relevance.sum(axis=1) + ra.absorbed, ra.target, rtol=1e-4, atol=1e-5)
    big = np.random.default_rng(2).normal(size=(5000, 6)).astype(np.float32)  # several numpy chunks
    net = LRPNet(arr.online)
    assert len(net.forward(big).chunks) == -(-5000 // LRPNet.NUMPY_CHUNK)
    np.testing.assert_allclose(net.q_values(big), learner.q_values(big), rtol=1e-5, atol=1e-5)


def _rewrite(path, tmp_path, change):
    with safe_open(str(path), framework="pt") as f:
        tensors, md = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()  # noqa: SIM118
    tensors, md = change(dict(tensors), dict(md))
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata=md)
    return bad


def _drop(name):
    return lambda t, md: ({k: v for k, v in t.items() if k != name}, md)


BAD_FILES = {
    "unknown tensor": lambda t, md: ({**t, "q.backdoor": torch.zeros(1)}, md),
    "missing tensor": _drop("bc.head.layers.2.bias"),
    "wrong shape": lambda t, md: ({**t, "q.head.layers.0.weight": torch.zeros(16, 9)}, md),
    "wrong dtype": lambda t, md: ({**t, "q.head.layers.0.bias": t["q.head.layers.0.bias"].double()}, md),
    "not finite": lambda t, md: ({**t, "q.head.layers.0.bias": t["q.head.layers.0.bias"] * float("nan")}, md),
    "bad config": lambda t, md: (t, {**md, "config": md["config"].replace('"algo": "hybrid"', '"algo": "foo"')}),
    "not a model": lambda t, md: (t, {**md, "format": "other"}),
}


def _refused_alike(path) -> str:
    """Both loaders refuse ``path``, with one message; returns it."""
    with pytest.raises(CdsLoadError) as torch_err:
        load_model(path)
    with pytest.raises(CdsLoadError) as numpy_err:
        load_arrays(path)
    assert str(numpy_err.value) == str(torch_err.value)
    return str(numpy_err.value)


@pytest.mark.parametrize("what", list(BAD_FILES))
def test_a_damaged_file_is_refused_with_load_models_message(what, tmp_path):
    cfg = LearnerConfig(network=NetworkConfig(encoder="mlp", fc_hidden=(16,)), bcq_threshold=0.3)
    path = save_model(tmp_path / "run", Learner(cfg, 8, 3), {})
    bad = _rewrite(path, tmp_path, BAD_FILES[what])
    assert _refused_alike(bad).startswith(f"{bad}: ")


def test_a_pickle_or_junk_is_refused_like_load_model(tmp_path):
    for name, data in (("pickle", b"\x80\x04\x95 junk"), ("junk", b"hello world, not a model")):
        p = tmp_path / f"{name}.safetensors"
        p.write_bytes(data)
        assert _refused_alike(p).startswith(f"{p}: ")


def test_loading_arrays_imports_no_torch(saved):
    _, path = saved
    code = ("import sys; from cds.rl.arrays import load_arrays; import numpy as np; "
            f"m = load_arrays({str(path)!r}).learner; m.q_values(np.zeros((3, 6), np.float32)); "
            "m.behaviour_probs(np.zeros((3, 6), np.float32)); assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_an_image_network_is_refused_in_one_line(tmp_path):
    cfg = LearnerConfig(network=NetworkConfig(encoder="conv", conv_filters=(4,), fc_hidden=(8,)))
    path = save_model(tmp_path / "run", Learner(cfg, 16, 3), {})
    with pytest.raises(CdsLoadError) as e:
        load_arrays(path)
    assert str(e.value) == ERR_CONV.format(path=path)
