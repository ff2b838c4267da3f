import json

import numpy as np
import pytest

from cds.rl.replay import ERR_CAPACITY, PrioritizedReplay, UniformReplay
from cds.rl.targets import per_importance_weights


def test_beta_anneals_linearly_from_beta0_to_one():
    r = PrioritizedReplay(8, beta0=0.4, beta_steps=10, rng=0)
    betas = []
    for _ in range(13):
        betas.append(r.beta)
        r.sample(4)
    np.testing.assert_allclose(betas[:11], 0.4 + 0.6 * np.arange(11) / 10)
    assert betas[11:] == [1.0, 1.0]


def test_stratified_sampling_one_draw_per_segment():
    r = PrioritizedReplay(4, rng=0)  # all at max priority: 4 equal segments = the 4 items
    for _ in range(20):
        idx, w = r.sample(4)
        assert list(idx) == [0, 1, 2, 3]
        np.testing.assert_array_equal(w, 1.0)
    r = PrioritizedReplay(100, rng=1)
    idx, _ = r.sample(10)
    assert list(idx // 10) == list(range(10))  # segment k of the total holds items 10k..10k+9


def test_update_priorities_and_weights():
    r = PrioritizedReplay(4, alpha=0.5, eps=1e-6, beta0=0.5, beta_steps=1000, rng=0)
    r.update_priorities(np.array([0, 1, 2]), np.array([0.0, -3.0, 1.0]))  # |delta| is used
    expected = np.array([(0 + 1e-6) ** 0.5, (3 + 1e-6) ** 0.5, (1 + 1e-6) ** 0.5, 1.0])
    np.testing.assert_allclose(r.priorities(), expected)
    assert r.max_priority == pytest.approx(expected[1])
    idx, w = r.sample(64)
    beta_used = 0.5
    np.testing.assert_allclose(
        w, per_importance_weights(expected[idx], expected.sum(), 4, beta_used), rtol=1e-6
    )
    assert w.max() == 1.0
    counts = np.bincount(r.sample(4000)[0], minlength=4)
    assert counts[0] == 0 or counts[0] < 5  # p_0 ~ 1e-3 of the total


def test_capacity_and_empty_errors():
    with pytest.raises(ValueError) as e:
        PrioritizedReplay(11, capacity=10)
    assert str(e.value) == ERR_CAPACITY.format(n=11, capacity=10)
    with pytest.raises(ValueError):
        UniformReplay(11, capacity=10)
    with pytest.raises(ValueError):
        PrioritizedReplay(0)


@pytest.mark.parametrize("kind", ["prioritized", "uniform"])
def test_state_dict_round_trip_continues_the_same_stream(kind):
    cls = PrioritizedReplay if kind == "prioritized" else UniformReplay
    a = cls(50, rng=np.random.default_rng(7))
    for _ in range(5):
        idx, _ = a.sample(8)
        a.update_priorities(idx, np.random.default_rng(0).random(8))
    state = a.state_dict()
    # JSON-able apart from the priorities array (which goes to safetensors)
    scalars = {k: v for k, v in state.items() if k != "priorities"}
    restored_state = json.loads(json.dumps(scalars))
    if "priorities" in state:
        restored_state["priorities"] = state["priorities"].copy()
    b = cls(50, rng=np.random.default_rng(999))
    b.load_state_dict(restored_state)
    for _ in range(5):
        ia, wa = a.sample(8)
        ib, wb = b.sample(8)
        assert np.array_equal(ia, ib) and np.array_equal(wa, wb)
        a.update_priorities(ia, wa)
        b.update_priorities(ib, wb)


def test_uniform_replay_interface():
    r = UniformReplay(10, rng=3)
    idx, w = r.sample(100)
    assert idx.dtype == np.int64 and idx.min() >= 0 and idx.max() < 10
    assert w.dtype == np.float32 and (w == 1).all()
    r.update_priorities(idx, np.ones(100))  # no-op


def test_state_of_the_wrong_kind_is_rejected():
    with pytest.raises(ValueError, match="uniform"):
        PrioritizedReplay(5).load_state_dict(UniformReplay(5).state_dict())
    with pytest.raises(ValueError, match="holds 5 transitions"):
        PrioritizedReplay(6).load_state_dict(PrioritizedReplay(5).state_dict())
