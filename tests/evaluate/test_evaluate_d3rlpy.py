"""d3rlpy baselines stored as safetensors (never pickles) and their MSBE."""

import dataclasses
import pickle

import numpy as np
import pytest

from cds.errors import CdsLoadError
from cds.evaluate.d3rlpy_baselines import final_config, fit, load_algo, msbe, save_algo
from cds.rl.transitions import Transitions


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    n, f = 300, 5
    return Transitions(obs=rng.normal(size=(n, f)).astype(np.float32), action=rng.integers(0, 4, n),
                       reward=rng.normal(size=n).astype(np.float32), next_obs=rng.normal(size=(n, f)).astype(np.float32),
                       terminal=(rng.random(n) < 0.2).astype(np.float32), timeout=np.zeros(n, bool),
                       behaviour_prob=np.full(n, 0.25, np.float32), stay_id=np.arange(n), step=np.zeros(n, np.int64))


@pytest.mark.parametrize("name", ["bcq", "bc"])
def test_safetensors_round_trip(tmp_path, data, name):
    algo = fit(name, data, 4, steps=20, batch_size=32)
    path = save_algo(tmp_path / "model.safetensors", algo, name, n_features=5, n_actions=4, batch_size=32)
    assert path.read_bytes()[8:9] == b"{"  # a safetensors header, not a pickle
    back, meta = load_algo(path)
    assert meta["algo"] == name
    x = data.obs[:50]
    assert (back.predict(x) == algo.predict(x)).all()
    if name != "bc":
        a = algo.predict(x)
        assert np.allclose(back.predict_value(x, a), algo.predict_value(x, a))
        assert msbe(back, data, gamma=0.9) == pytest.approx(msbe(algo, data, gamma=0.9))


def test_load_refuses_pickles_and_foreign_files(tmp_path):
    p = tmp_path / "model.safetensors"
    p.write_bytes(pickle.dumps({"weights": [1, 2, 3]}))
    with pytest.raises(CdsLoadError, match="not a cds d3rlpy weights file"):
        load_algo(p)
    with pytest.raises(CdsLoadError, match="missing or not .safetensors"):
        load_algo(tmp_path / "model.pt")


def test_msbe_without_bootstrap_is_the_squared_reward_error(data):
    algo = fit("dqn", data, 4, steps=10, batch_size=32)
    done = dataclasses.replace(data, terminal=np.ones(len(data), np.float32))
    q_sa = np.asarray(algo.predict_value(data.obs, data.action), float)
    assert msbe(algo, done, gamma=0.99) == pytest.approx(np.mean((data.reward - q_sa) ** 2), rel=1e-5)
    # with bootstrapping, the target adds gamma * Q(s', greedy(s')) where not terminal
    q_next = np.asarray(algo.predict_value(data.next_obs, algo.predict(data.next_obs)), float)
    y = data.reward + 0.5 * (1 - data.terminal) * q_next
    assert msbe(algo, data, gamma=0.5) == pytest.approx(np.mean((y - q_sa) ** 2), rel=1e-5)


def test_tuned_settings_travel_with_the_weights_and_the_final_config_records_them(tmp_path, data):
    settings = {"target_update_interval": 50, "action_flexibility": 0.1, "beta": 0.1}
    algo = fit("bcq", data, 4, steps=20, batch_size=32, settings=settings)
    cfg = final_config(algo)
    assert (cfg["target_update_interval"], cfg["action_flexibility"], cfg["beta"], cfg["batch_size"]) == (50, 0.1, 0.1, 32)
    path = save_algo(tmp_path / "model.safetensors", algo, "bcq", n_features=5, n_actions=4, batch_size=32,
                     settings=settings)
    back, _ = load_algo(path)
    assert final_config(back)["action_flexibility"] == 0.1
    assert (back.predict(data.obs[:50]) == algo.predict(data.obs[:50])).all()
    assert final_config(fit("dqn", data, 4, steps=5, batch_size=32))["target_update_interval"] == 8000  # d3rlpy's
    with pytest.raises(ValueError) as e:
        fit("dqn", data, 4, steps=5, settings={"alpha": 1.0})
    assert str(e.value) == "d3rlpy dqn: setting 'alpha' is not tunable here; valid: learning_rate, target_update_interval"
