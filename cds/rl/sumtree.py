"""A vectorised, array-backed sum tree for prioritized replay.

Layout: ``tree[1]`` is the root, node ``i`` has children ``2i`` and ``2i+1``, the leaves
are ``tree[cap:2cap]`` (``cap`` = capacity rounded up to a power of two, padding leaves
hold 0). Every internal node equals the sum of its two children *exactly as computed by
float64 addition*, so rebuilding a tree from its leaves gives the same array bit for bit.

Both ``update`` and ``find`` work on whole batches: they walk the tree one level at a
time with numpy fancy indexing, never looping in Python over batch items.
"""

from __future__ import annotations

import numpy as np


class SumTree:
    def __init__(self, capacity: int, priorities: np.ndarray | None = None):
        if capacity < 1:
            raise ValueError(f"SumTree capacity must be >= 1, got {capacity}")
        self.n = int(capacity)
        self.capacity = 1 << max(0, (self.n - 1).bit_length())  # next power of two
        self.depth = self.capacity.bit_length() - 1  # levels below the root
        self.tree = np.zeros(2 * self.capacity, dtype=np.float64)
        if priorities is not None:
            self.set_all(priorities)

    # ------------------------------------------------------------------ writes
    def set_all(self, priorities: np.ndarray) -> None:
        """Set every leaf at once and rebuild the tree bottom-up (O(cap))."""
        p = np.asarray(priorities, dtype=np.float64)
        if p.shape != (self.n,):
            raise ValueError(f"SumTree.set_all: expected {self.n} priorities, got shape {p.shape}")
        _check_priorities(p)
        self.tree[:] = 0.0
        self.tree[self.capacity : self.capacity + self.n] = p
        for level in range(self.depth - 1, -1, -1):
            lo, hi = 1 << level, 1 << (level + 1)
            self.tree[lo:hi] = self.tree[2 * lo : 2 * hi : 2] + self.tree[2 * lo + 1 : 2 * hi : 2]

    def update(self, idx: np.ndarray, priorities: np.ndarray) -> None:
        """Set leaves ``idx`` to ``priorities``; with repeated indices the last one wins."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        p = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if idx.shape != p.shape:
            raise ValueError(f"SumTree.update: {idx.size} indices but {p.size} priorities")
        if idx.size == 0:
            return
        if idx.min() < 0 or idx.max() >= self.n:
            raise IndexError(f"SumTree.update: index out of range [0, {self.n})")
        _check_priorities(p)
        # keep the last occurrence of each index (numpy's fancy assignment does not promise it)
        rev_unique, rev_pos = np.unique(idx[::-1], return_index=True)
        idx, p = rev_unique, p[::-1][rev_pos]
        node = idx + self.capacity
        self.tree[node] = p
        left, right = self.tree[0::2], self.tree[1::2]  # left[i] = tree[2i], right[i] = tree[2i + 1]
        for _ in range(self.depth):
            node >>= 1  # duplicates write the same value, so no unique() needed
            self.tree[node] = left[node] + right[node]

    # ------------------------------------------------------------------ reads
    @property
    def total(self) -> float:
        return float(self.tree[1])

    def leaves(self) -> np.ndarray:
        """The n priorities (a copy)."""
        return self.tree[self.capacity : self.capacity + self.n].copy()

    def get(self, idx: np.ndarray) -> np.ndarray:
        return self.tree[np.asarray(idx, dtype=np.int64) + self.capacity]

    def find(self, prefix_sums: np.ndarray) -> np.ndarray:
        """For each u, the first leaf i with cumsum(p)[i] > u (np.searchsorted side='right').

        Descends all batch items together, one level at a time: go right (and subtract the
        left sum) when u >= sum(left), else go left. Only leaves with p > 0 are returned
        while total > 0: u is clipped below the total, and the rare item that float
        round-off still lands on a zero leaf is redone by a search over the leaves.
        """
        total = self.total
        if total <= 0.0:
            raise ValueError("SumTree.find: all priorities are zero")
        u = np.minimum(np.array(prefix_sums, dtype=np.float64).reshape(-1), np.nextafter(total, 0.0))
        u0 = u.copy()
        node = np.ones(u.shape, dtype=np.int64)
        tree = self.tree
        for _ in range(self.depth):
            node <<= 1
            left_sum = tree[node]
            go_right = u >= left_sum
            np.subtract(u, left_sum, out=u, where=go_right)
            node += go_right
        leaf = node - self.capacity
        bad = tree[node] <= 0.0
        if bad.any():  # float round-off at a subtree boundary: fall back to an exact search
            leaves = tree[self.capacity : self.capacity + self.n]
            pos = np.flatnonzero(leaves > 0.0)
            csum = np.cumsum(leaves[pos])
            leaf[bad] = pos[np.minimum(np.searchsorted(csum, u0[bad], side="right"), pos.size - 1)]
        return leaf


def _check_priorities(p: np.ndarray) -> None:
    if not np.all(np.isfinite(p)) or (p.size and p.min() < 0):
        raise ValueError("SumTree: priorities must be finite and >= 0")
