"""A vectorised, array-backed sum tree for prioritized replay.

The tree has fan-out ``k`` (a power of two, 32 by default; k = 2 is the textbook binary
sum tree) and ``capacity`` leaves, ``n`` rounded up to a power of ``k`` (so a power of
two); padding leaves hold 0. Level ``l`` (0 = root) is the slice
``tree[offset[l] : offset[l] + k**l]``, and node ``j`` of level ``l`` has the children
``k j .. k j + k - 1`` of level ``l + 1``. Every internal node equals the float64 sum of
its children in this fixed order, so a tree rebuilt from its leaves is the same array
bit for bit.

``update`` and ``find`` work on whole batches: they walk the tree one level at a time
with numpy fancy indexing and never loop in Python over batch items. A wide fan-out
means few levels (4 for a million leaves with k = 32), i.e. few numpy calls per batch,
which is what costs time for batches of 64 (measured: find + update of 64 items at
20 000 leaves take ~130 us with k = 32 and ~420 us with k = 2).
"""

from __future__ import annotations

import numpy as np


class SumTree:
    def __init__(self, capacity: int, priorities: np.ndarray | None = None, fanout: int = 32):
        if capacity < 1:
            raise ValueError(f"SumTree capacity must be >= 1, got {capacity}")
        if fanout < 2 or fanout & (fanout - 1):
            raise ValueError(f"SumTree fanout must be a power of two >= 2, got {fanout}")
        self.n, self.k = int(capacity), int(fanout)
        self.depth = 0  # levels below the root
        while self.k**self.depth < self.n:
            self.depth += 1
        self.capacity = self.k**self.depth
        self.offset = [sum(self.k**i for i in range(level)) for level in range(self.depth + 1)]
        self.tree = np.zeros(self.offset[-1] + self.capacity, dtype=np.float64)
        self._leaves = self.tree[self.offset[-1] :]
        self._children = [  # level l viewed as (nodes of level l - 1, k children)
            self.tree[self.offset[level] : self.offset[level] + self.k**level].reshape(-1, self.k)
            for level in range(1, self.depth + 1)
        ]
        if priorities is not None:
            self.set_all(priorities)

    # ------------------------------------------------------------------ writes
    def set_all(self, priorities: np.ndarray) -> None:
        """Set every leaf at once and rebuild the tree bottom-up (O(capacity))."""
        p = np.asarray(priorities, dtype=np.float64)
        if p.shape != (self.n,):
            raise ValueError(f"SumTree.set_all: expected {self.n} priorities, got shape {p.shape}")
        _check_priorities(p)
        self.tree[:] = 0.0
        self._leaves[: self.n] = p
        for level in range(self.depth, 0, -1):
            parent = self.tree[self.offset[level - 1] : self.offset[level - 1] + self.k ** (level - 1)]
            parent[:] = _sum_children(self._children[level - 1])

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
        node, p = rev_unique, p[::-1][rev_pos]
        self._leaves[node] = p
        for level in range(self.depth, 0, -1):
            node = node // self.k  # duplicates write the same value, so no unique() needed
            self.tree[self.offset[level - 1] + node] = _sum_children(self._children[level - 1][node])

    # ------------------------------------------------------------------ reads
    @property
    def total(self) -> float:
        return float(self.tree[0])

    def leaves(self) -> np.ndarray:
        """The n priorities (a copy)."""
        return self._leaves[: self.n].copy()

    def get(self, idx: np.ndarray) -> np.ndarray:
        return self._leaves[np.asarray(idx, dtype=np.int64)]

    def find(self, prefix_sums: np.ndarray) -> np.ndarray:
        """For each u, the first leaf i with cumsum(p)[i] > u (np.searchsorted side='right').

        Descends all batch items together, one level at a time: among the k children of
        the current node pick the first whose running sum exceeds u, and subtract the sums
        of the children left of it. Only leaves with p > 0 are returned while total > 0:
        u is clipped below the total, and the rare item that float round-off still lands
        on a zero leaf is redone by an exact search over the leaves.
        """
        total = self.total
        if total <= 0.0:
            raise ValueError("SumTree.find: all priorities are zero")
        top = np.nextafter(total, 0.0)
        u = np.minimum(np.asarray(prefix_sums, dtype=np.float64).reshape(-1), top)  # a new array
        node = np.zeros(u.shape, dtype=np.int64)
        rows = np.arange(u.size)
        for children in self._children:
            csum = np.cumsum(children[node], axis=1)  # (B, k) running sums of the children
            j = np.minimum((csum <= u[:, None]).sum(axis=1), self.k - 1)
            u -= np.where(j > 0, csum[rows, j - 1], 0.0)
            node = node * self.k + j
        bad = self._leaves[node] <= 0.0
        if bad.any():  # float round-off at a subtree boundary: fall back to an exact search
            leaves = self._leaves[: self.n]
            pos = np.flatnonzero(leaves > 0.0)
            csum = np.cumsum(leaves[pos])
            u0 = np.minimum(np.asarray(prefix_sums, dtype=np.float64).reshape(-1)[bad], top)
            node[bad] = pos[np.minimum(np.searchsorted(csum, u0, side="right"), pos.size - 1)]
        return node


def _sum_children(children: np.ndarray) -> np.ndarray:
    """Row sums of a (m, k) block. ``set_all`` and ``update`` both sum contiguous rows of
    length k with this one reduction, so they agree bit for bit (tested)."""
    return children.sum(axis=1)


def _check_priorities(p: np.ndarray) -> None:
    if not np.all(np.isfinite(p)) or (p.size and p.min() < 0):
        raise ValueError("SumTree: priorities must be finite and >= 0")
