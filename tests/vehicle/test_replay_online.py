import numpy as np
import pytest

from cds.rl.replay import ERR_EMPTY, PrioritizedReplay, UniformReplay


def test_prioritized_add_fills_a_ring_and_samples_only_filled_slots():
    r = PrioritizedReplay(4, alpha=1.0, beta0=1.0, eps=1e-9, rng=0, size=0)
    with pytest.raises(ValueError, match=ERR_EMPTY):
        r.sample(2)
    assert r.add(3).tolist() == [0, 1, 2] and r.size == 3
    idx, w = r.sample(64)
    assert set(idx.tolist()) <= {0, 1, 2}
    r.update_priorities(np.array([0, 1, 2]), np.array([1.0, 2.0, 5.0]))  # p = |td| (alpha 1)
    assert r.add(2).tolist() == [3, 0] and r.size == 4  # slot 0 (oldest) is overwritten
    np.testing.assert_allclose(r.priorities(), [5.0, 2.0, 5.0, 5.0])  # new items: running max
    idx, w = r.sample(64)
    assert set(idx.tolist()) == {0, 1, 2, 3}  # stratified over the total 17: every slot is hit
    # beta = 1: w_i = (N P(i))^-1 / max_j w_j = p_min / p_i over the batch (the smallest p is 2)
    p = r.priorities()[idx]
    np.testing.assert_allclose(w, 2.0 / p, rtol=1e-6)


def test_uniform_add_and_state_round_trip():
    r = UniformReplay(5, rng=1, size=0)
    r.add(2)
    assert set(r.sample(100)[0].tolist()) == {0, 1}
    s = r.state_dict()
    r2 = UniformReplay(5, rng=2, size=0)
    r2.load_state_dict(s)
    assert (r2.size, r2.next) == (2, 2) and r2.sample(10)[0].tolist() == r.sample(10)[0].tolist()


def test_offline_default_is_unchanged():
    r = PrioritizedReplay(3, rng=0)
    assert r.size == 3 and "size" not in r.state_dict()
