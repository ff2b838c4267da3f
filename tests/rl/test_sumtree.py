"""The vectorised sum tree against a brute-force sampler (np.searchsorted over a cumsum)."""

import numpy as np
import pytest

from cds.rl.sumtree import SumTree


def brute_force(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.searchsorted(np.cumsum(p), u, side="right")


@pytest.mark.parametrize("fanout", [2, 16])
@pytest.mark.parametrize("n", [1, 2, 3, 7, 1000, 1024, 1025])
def test_find_matches_brute_force_with_ties_and_zeros(n, fanout):
    rng = np.random.default_rng(n)
    p = rng.integers(0, 5, n) / 4.0  # multiples of 1/4: every partial sum is exact, many ties and zeros
    if p.sum() == 0:
        p[-1] = 1.0
    tree = SumTree(n, p, fanout=fanout)
    assert tree.capacity >= n and tree.capacity & (tree.capacity - 1) == 0  # a power of two
    assert tree.total == p.sum()
    u = rng.random(4000) * tree.total
    u[:3] = [0.0, np.nextafter(tree.total, 0), 0.25]
    got = tree.find(u)
    assert np.array_equal(got, brute_force(p, u))
    assert (p[got] > 0).all()


def test_find_on_random_float_priorities_agrees_away_from_boundaries():
    rng = np.random.default_rng(1)
    p = rng.random(5000) ** 3
    p[rng.random(5000) < 0.2] = 0.0
    tree = SumTree(5000, p)
    u = rng.random(20000) * tree.total
    got, ref = tree.find(u), brute_force(p, u)
    csum = np.cumsum(p)
    mismatch = got != ref
    # any disagreement can only come from float round-off at a cumulative-sum boundary
    for i in np.flatnonzero(mismatch):
        assert abs(csum[min(got[i], ref[i])] - u[i]) < 1e-9 * tree.total
    assert mismatch.mean() < 1e-3
    assert (p[got] > 0).all()


def test_u_at_or_past_the_total_lands_on_the_last_positive_leaf():
    p = np.array([0.0, 1.0, 2.0, 0.0, 0.0])
    tree = SumTree(5, p)
    assert list(tree.find([3.0, 3.5, 1e9, 0.0])) == [2, 2, 2, 1]


@pytest.mark.parametrize("fanout", [2, 4, 16])
def test_update_batched_with_duplicates_last_wins_and_sums_stay_exact(fanout):
    rng = np.random.default_rng(2)
    tree = SumTree(100, np.ones(100), fanout=fanout)
    idx = np.array([3, 7, 3, 99, 0])
    tree.update(idx, np.array([5.0, 2.0, 9.0, 0.0, 0.5]))
    expected = np.ones(100)
    expected[[7, 3, 99, 0]] = [2.0, 9.0, 0.0, 0.5]
    assert np.array_equal(tree.leaves(), expected)
    assert tree.total == expected.sum()
    for _ in range(50):  # random batched updates keep every internal node = the sum of its children
        i = rng.integers(0, 100, 64)
        tree.update(i, rng.random(64))
    for level in range(tree.depth):
        parents = tree.tree[tree.offset[level] : tree.offset[level] + fanout**level]
        children = tree.tree[tree.offset[level + 1] : tree.offset[level + 1] + fanout ** (level + 1)]
        assert np.array_equal(parents, children.reshape(-1, fanout).sum(axis=1))
    rebuilt = SumTree(100, tree.leaves(), fanout=fanout)
    assert np.array_equal(rebuilt.tree, tree.tree)  # rebuilding from the leaves is bit-exact


def test_sampling_distribution_chi_square():
    rng = np.random.default_rng(3)
    n = 50
    p = rng.integers(0, 10, n).astype(float)
    p[:5] = 0.0
    tree = SumTree(n, p)
    draws = 200_000
    counts = np.bincount(tree.find(rng.random(draws) * tree.total), minlength=n)
    assert counts[p == 0].sum() == 0
    expected = draws * p / p.sum()
    pos = expected > 0
    chi2 = ((counts[pos] - expected[pos]) ** 2 / expected[pos]).sum()
    dof = pos.sum() - 1
    # chi-square with dof ~ 40: mean dof, sd sqrt(2 dof); 5 sd is a generous, still sharp bound
    assert chi2 < dof + 5 * np.sqrt(2 * dof)


def test_bad_inputs():
    with pytest.raises(ValueError):
        SumTree(0)
    with pytest.raises(ValueError, match="power of two"):
        SumTree(4, fanout=3)
    tree = SumTree(4)
    with pytest.raises(ValueError, match="all priorities are zero"):
        tree.find([0.0])
    with pytest.raises(ValueError, match="finite and >= 0"):
        tree.update([0], [-1.0])
    with pytest.raises(IndexError):
        tree.update([4], [1.0])
    with pytest.raises(ValueError, match="expected 4 priorities"):
        tree.set_all(np.ones(3))
