import numpy as np
import pytest

from cds.rl import Transitions

from ._helpers import make_transitions


def fields(tr):
    return {k: getattr(tr, k) for k in Transitions.__dataclass_fields__}


def test_valid_transitions_and_subset():
    tr = make_transitions(20, n_features=3)
    assert len(tr) == 20 and tr.n_features == 3
    sub = tr.subset([0, 5, 5])
    assert len(sub) == 3 and np.array_equal(sub.obs[1], tr.obs[5])
    mask = np.zeros(20, bool)
    mask[::2] = True
    assert len(tr.subset(mask)) == 10
    assert len(tr.subset([])) == 0


@pytest.mark.parametrize(
    "name, value, message",
    [
        (
            "obs",
            lambda f: f["obs"].astype(np.float64),
            "Transitions.obs: expected dtype float32, got float64",
        ),
        (
            "action",
            lambda f: f["action"].astype(np.int32),
            "Transitions.action: expected dtype int64, got int32",
        ),
        ("reward", lambda f: f["reward"][:-1], "Transitions.reward: has 19 rows but obs has 20"),
        (
            "terminal",
            lambda f: f["terminal"].reshape(-1, 1),
            "Transitions.terminal: expected shape (N,), got (20, 1)",
        ),
        (
            "next_obs",
            lambda f: f["next_obs"][:, :2],
            "Transitions.next_obs: shape (20, 2) differs from obs shape (20, 3)",
        ),
        (
            "obs",
            lambda f: f["obs"].ravel()[:20],
            "Transitions.obs: expected shape (N, F) or (N, C, H, W), got (20,)",
        ),
        ("timeout", lambda f: [False] * 20, "Transitions.timeout: expected a numpy array, got list"),
    ],
)
def test_bad_shapes_and_dtypes(name, value, message):
    f = fields(make_transitions(20, n_features=3))
    f[name] = value(f)
    with pytest.raises(ValueError) as e:
        Transitions(**f)
    assert str(e.value) == message


def test_bad_values():
    f = fields(make_transitions(20, n_features=3))
    f["reward"] = f["reward"].copy()
    f["reward"][4] = np.nan
    with pytest.raises(ValueError, match=r"Transitions.reward: non-finite value in row 4"):
        Transitions(**f)
    f = fields(make_transitions(20, n_features=3))
    f["terminal"] = np.zeros(20, np.float32)
    f["timeout"] = np.zeros(20, bool)
    f["terminal"][2] = 1.0
    f["timeout"][2] = True
    with pytest.raises(ValueError, match="row 2 is both terminal and timeout"):
        Transitions(**f)
    f["timeout"][2] = False
    f["terminal"][3] = 0.5
    with pytest.raises(ValueError, match="values must be 0.0 or 1.0, row 3"):
        Transitions(**f)


def test_sha256_names_the_training_arrays_timeout_and_shape_included():
    tr = make_transitions(20, 4, 3, seed=0)
    assert tr.sha256() == make_transitions(20, 4, 3, seed=0).sha256()
    assert tr.sha256() == tr.subset(np.arange(20)).sha256()  # a copy of the same data
    flipped = tr.subset(np.arange(20))
    flipped.timeout[0] = not flipped.timeout[0]
    assert flipped.sha256() != tr.sha256()
    # the same bytes in another shape are other data
    reshaped = Transitions(**{**{f: getattr(tr, f) for f in ("action", "reward", "terminal", "timeout",
                                                                "behaviour_prob", "stay_id", "step")},
                              "obs": tr.obs.reshape(20, 2, 2, 1), "next_obs": tr.next_obs.reshape(20, 2, 2, 1)})
    assert reshaped.sha256() != tr.sha256()
