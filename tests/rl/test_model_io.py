"""save_model / load_model: safetensors only, with exact error texts for what is refused."""

import pickle

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from cds.errors import CdsLoadError
from cds.rl import Learner, LearnerConfig, NetworkConfig, load_model, save_model
from cds.rl.learner import ERR_NOT_TRAINABLE
from cds.rl.model_io import (
    ERR_LOAD_CORRUPT,
    ERR_LOAD_MISSING_TENSOR,
    ERR_LOAD_NOT_FOUND,
    ERR_LOAD_NOT_MODEL,
    ERR_LOAD_NOT_SAFETENSORS,
    ERR_LOAD_PICKLE,
    ERR_LOAD_SHAPE,
    ERR_LOAD_UNKNOWN_TENSOR,
)

NET = NetworkConfig(d_model=8, n_heads=2, d_k=4, d_ff=16, fc_hidden=(16,))


@pytest.fixture
def saved(tmp_path):
    learner = Learner(LearnerConfig(network=NET, bcq_threshold=0.3), 5, 3)
    path = save_model(tmp_path / "run", learner, {"feature_names": list("abcde"), "seed": np.int64(42)})
    return learner, path


def _tensors_and_metadata(path):
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()  # noqa: SIM118


def test_round_trip(saved):
    learner, path = saved
    assert path.name == "model.safetensors"
    loaded, meta = load_model(path.parent)
    assert meta == {"feature_names": list("abcde"), "seed": 42}
    assert loaded.config == learner.config and (loaded.n_features, loaded.n_actions) == (5, 3)
    x = np.random.default_rng(0).normal(size=(10, 5)).astype(np.float32)
    np.testing.assert_array_equal(loaded.q_values(x), learner.q_values(x))
    np.testing.assert_array_equal(loaded.behaviour_probs(x), learner.behaviour_probs(x))
    for (_, a), (_, b) in zip(loaded.online.state_dict().items(), loaded.target.state_dict().items()):
        assert torch.equal(a, b)
    assert not loaded.online.training
    with pytest.raises(ValueError) as e:
        loaded.update(
            *(torch.zeros(1, 5),) * 1,
            torch.zeros(1, dtype=torch.long),
            torch.zeros(1),
            torch.zeros(1, 5),
            torch.zeros(1),
            torch.ones(1),
        )
    assert str(e.value) == ERR_NOT_TRAINABLE


def test_load_does_not_touch_the_global_torch_rng(saved):
    _, path = saved
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    load_model(path)
    assert torch.equal(torch.rand(3), expected)


def test_pickle_renamed_to_safetensors_is_refused(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(pickle.dumps({"q.head.layers.0.weight": [1.0, 2.0]}))
    with pytest.raises(CdsLoadError) as e:
        load_model(path)
    assert str(e.value) == ERR_LOAD_PICKLE.format(path=path)
    assert (
        str(e.value)
        == f"{path}: is a pickle (or torch.save) file, not safetensors; cds refuses to load pickles"
    )


def test_torch_save_file_is_refused(tmp_path):
    path = tmp_path / "model.safetensors"
    torch.save({"w": torch.zeros(2)}, path)
    with pytest.raises(CdsLoadError) as e:
        load_model(path)
    assert str(e.value) == ERR_LOAD_PICKLE.format(path=path)


def test_other_files_are_refused(tmp_path, saved):
    missing = tmp_path / "nope" / "model.safetensors"
    with pytest.raises(CdsLoadError) as e:
        load_model(missing)
    assert str(e.value) == ERR_LOAD_NOT_FOUND.format(path=missing)
    pt = tmp_path / "model.pt"
    pt.write_bytes(saved[1].read_bytes())
    with pytest.raises(CdsLoadError) as e:
        load_model(pt)
    assert str(e.value) == ERR_LOAD_NOT_SAFETENSORS.format(path=pt)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"hello world, not a model")
    with pytest.raises(CdsLoadError) as e:
        load_model(junk)
    assert str(e.value) == ERR_LOAD_CORRUPT.format(path=junk, reason="bad header length")
    other = tmp_path / "other.safetensors"
    save_file({"x": torch.zeros(1)}, str(other))
    with pytest.raises(CdsLoadError) as e:
        load_model(other)
    assert str(e.value) == ERR_LOAD_NOT_MODEL.format(path=other, format=None, expected="cds-model")


def test_wrong_shape_tensor_is_refused(saved, tmp_path):
    _, path = saved
    tensors, md = _tensors_and_metadata(path)
    tensors["q.head.layers.0.weight"] = torch.zeros(16, 9)  # expects (16, 8)
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata=md)
    with pytest.raises(CdsLoadError) as e:
        load_model(bad)
    assert str(e.value) == ERR_LOAD_SHAPE.format(
        path=bad, name="q.head.layers.0.weight", got="(16, 9)", expected="(16, 8)"
    )
    assert (
        str(e.value)
        == f"{bad}: tensor 'q.head.layers.0.weight' has shape (16, 9) but the model expects (16, 8)"
    )


def test_unknown_and_missing_tensor_names_are_refused(saved, tmp_path):
    _, path = saved
    tensors, md = _tensors_and_metadata(path)
    extra = dict(tensors, **{"q.backdoor": torch.zeros(1)})
    bad = tmp_path / "extra.safetensors"
    save_file(extra, str(bad), metadata=md)
    with pytest.raises(CdsLoadError) as e:
        load_model(bad)
    assert str(e.value) == ERR_LOAD_UNKNOWN_TENSOR.format(path=bad, names="q.backdoor")
    assert str(e.value) == f"{bad}: unknown tensor name(s): q.backdoor"
    fewer = {k: v for k, v in tensors.items() if k != "bc.head.layers.2.bias"}
    bad2 = tmp_path / "fewer.safetensors"
    save_file(fewer, str(bad2), metadata=md)
    with pytest.raises(CdsLoadError) as e:
        load_model(bad2)
    assert str(e.value) == ERR_LOAD_MISSING_TENSOR.format(path=bad2, names="bc.head.layers.2.bias")


def test_bad_config_in_metadata_is_refused(saved, tmp_path):
    _, path = saved
    tensors, md = _tensors_and_metadata(path)
    md = dict(md, config=md["config"].replace('"algo": "hybrid"', '"algo": "foo"'))
    bad = tmp_path / "cfg.safetensors"
    save_file(tensors, str(bad), metadata=md)
    with pytest.raises(CdsLoadError) as e:
        load_model(bad)
    assert str(e.value) == (
        f"{bad}: bad model metadata: LearnerConfig.algo: invalid value 'foo'; "
        "valid choices: hybrid, ddqn, dqn"
    )
