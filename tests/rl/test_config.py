import dataclasses
import json

import pytest

from cds.rl.config import PRESETS, LearnerConfig, NetworkConfig

LEARNER_KEYS = ", ".join(LearnerConfig.__dataclass_fields__)
NETWORK_KEYS = ", ".join(NetworkConfig.__dataclass_fields__)


def test_unknown_key_is_rejected_with_the_valid_ones():
    with pytest.raises(ValueError) as e:
        LearnerConfig.from_dict({"gama": 0.9})
    assert str(e.value) == f"LearnerConfig: unknown key 'gama'; valid keys: {LEARNER_KEYS}"


def test_unknown_nested_network_key_is_rejected():
    with pytest.raises(ValueError) as e:
        LearnerConfig.from_dict({"network": {"heads": 4}})
    assert str(e.value) == f"NetworkConfig: unknown key 'heads'; valid keys: {NETWORK_KEYS}"


def test_bad_choice_names_the_value_and_the_choices():
    with pytest.raises(ValueError) as e:
        LearnerConfig.from_dict({"algo": "foo"})
    assert str(e.value) == "LearnerConfig.algo: invalid value 'foo'; valid choices: hybrid, ddqn, dqn"
    with pytest.raises(ValueError) as e:
        NetworkConfig(norm="middle")
    assert str(e.value) == "NetworkConfig.norm: invalid value 'middle'; valid choices: pre, post"


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"gamma": 1.5}, "LearnerConfig.gamma: invalid value 1.5; must be in [0, 1]"),
        ({"batch_size": 0}, "LearnerConfig.batch_size: invalid value 0; must be an integer >= 1"),
        ({"batch_size": 64.0}, "LearnerConfig.batch_size: invalid value 64.0; must be an integer >= 1"),
        ({"lr": -1}, "LearnerConfig.lr: invalid value -1; must be > 0"),
        (
            {"bcq_threshold": 2},
            "LearnerConfig.bcq_threshold: invalid value 2; must be null/None or a number in [0, 1]",
        ),
        (
            {"network": {"dropout": 1.0}},
            "NetworkConfig.dropout: invalid value 1.0; must be a number in [0, 1)",
        ),
        (
            {"network": {"fc_hidden": [64, 0]}},
            "NetworkConfig.fc_hidden: invalid value (64, 0); must be a list of integers >= 1",
        ),
    ],
)
def test_bad_values(changes, message):
    with pytest.raises(ValueError) as e:
        LearnerConfig.from_dict(changes)
    assert str(e.value) == message


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_to_dict_from_dict_round_trip_through_json(name):
    cfg = PRESETS[name]
    again = LearnerConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    assert again.to_dict() == cfg.to_dict()


def test_paper_preset_is_table_1():
    p = PRESETS["paper"]
    assert (p.seed, p.batch_size, p.lr, p.lr_decay, p.tau, p.replay_capacity) == (
        42,
        64,
        3e-5,
        0.95,
        0.005,
        1_000_000,
    )
    assert (p.per_alpha, p.per_beta0, p.gamma, p.early_stop_delta, p.early_stop_patience) == (
        0.6,
        0.4,
        0.99,
        1e-4,
        10,
    )
    n = p.network
    assert (n.n_heads, n.d_k, n.d_model, n.fc_hidden, n.dropout) == (12, 64, 128, (2048, 1024, 512, 256), 0.3)
    assert n.conv_filters == (512, 256, 128, 64, 32, 16) and n.conv_kernel == 3
    assert p.algo == "hybrid"


def test_algo_flags():
    hybrid, ddqn, dqn = (LearnerConfig(algo=a) for a in ("hybrid", "ddqn", "dqn"))
    assert (hybrid.encoder, hybrid.prioritized, hybrid.double) == ("attention", True, True)
    assert (ddqn.encoder, ddqn.prioritized, ddqn.double) == ("mlp", False, True)
    assert (dqn.encoder, dqn.prioritized, dqn.double) == ("mlp", False, False)


def test_frozen_and_replace():
    cfg = LearnerConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gamma = 0.5
    assert cfg.replace(gamma=0.5).gamma == 0.5
    with pytest.raises(ValueError, match="unknown key 'gamm'"):
        cfg.replace(gamm=0.5)
