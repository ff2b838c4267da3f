"""The counts the audit is made of: row indicators per policy and class, and their totals per group.

* :class:`Layout`: where each policy's indicators sit in the row-indicator matrix ``V``;
* :class:`Grouping`: an attribute (or intersection) with its groups, sizes and reference group,
  and the totals of ``V`` per group on the data and per stay resample (:mod:`.bootstrap`);
* :class:`PolicyCounts`: one policy's slice of a grouping's totals, by name.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .bootstrap import group_totals
from .classes import ActionClass

SEP = "×"  # joins attribute names and group values of intersections: "gender×race", "F×BLACK"


def attribute_name(cols: Sequence[str]) -> str:
    return SEP.join(cols)


def _group_codes(recs: pd.DataFrame, cols: Sequence[str], cache: dict | None = None
                 ) -> tuple[np.ndarray, list[tuple], list[str]]:
    """Integer group code per row (groups in sorted order), the groups' value tuples and labels.
    ``cache`` keeps each column's factorisation across the attribute sets that share it."""
    codes = np.zeros(len(recs), np.int64)
    levels = []
    for c in cols:
        if cache is not None and c in cache:
            code, uniq = cache[c]
        else:
            code, uniq = pd.factorize(recs[c].astype(str), sort=True)
            if cache is not None:
                cache[c] = (code, uniq)
        levels.append(list(uniq))
        codes = codes * len(uniq) + code
    present, codes = np.unique(codes, return_inverse=True)
    values = []
    for k in present:
        tup = []
        for lv in reversed(levels):
            tup.append(lv[k % len(lv)])
            k //= len(lv)
        values.append(tuple(reversed(tup)))
    return codes.astype(np.int64), values, [SEP.join(v) for v in values]


@dataclass(frozen=True)
class Layout:
    """Where each policy's row indicators sit in the matrix ``V`` (rows x width).

    Per policy, one block: the row belongs to the policy (``rows``), then per class the policy
    selects the class (``sel``) and, with a label, the label is positive (``pos``), negative
    (``neg``), and both selected and positive (``tp``); without a label these three are empty. A
    row whose action is missing (< 0) belongs to no policy's block.
    """

    n_policies: int
    n_classes: int
    with_label: bool = True

    @property
    def block(self) -> int:
        return 1 + (4 if self.with_label else 1) * self.n_classes

    @property
    def width(self) -> int:
        return self.n_policies * self.block

    def _part(self, i: int, k: int) -> slice:
        if k > 0 and not self.with_label:
            return slice(0, 0)
        start = i * self.block + (0 if k < 0 else 1 + k * self.n_classes)
        return slice(start, start + (1 if k < 0 else self.n_classes))

    def rows(self, i: int) -> slice:
        return self._part(i, -1)

    def sel(self, i: int) -> slice:
        return self._part(i, 0)

    def pos(self, i: int) -> slice:
        return self._part(i, 1)

    def neg(self, i: int) -> slice:
        return self._part(i, 2)

    def tp(self, i: int) -> slice:
        return self._part(i, 3)


def _indicators(recs: pd.DataFrame, pols: Mapping[str, str], label_col: str | None,
                classes: Sequence[ActionClass]) -> tuple[np.ndarray, Layout]:
    """The row indicator matrix ``V`` (float32) and its :class:`Layout`."""
    layout = Layout(len(pols), len(classes), label_col is not None)
    V = np.zeros((len(recs), layout.width), np.float32)
    lab = recs[label_col].to_numpy() if label_col else None
    for i, pcol in enumerate(pols.values()):
        act = recs[pcol].to_numpy()
        mine = act >= 0
        sel = np.stack([np.isin(act, c.actions) for c in classes], axis=1) & mine[:, None]
        V[:, layout.rows(i)] = mine[:, None]
        V[:, layout.sel(i)] = sel
        if lab is not None:
            pos = np.stack([np.isin(lab, c.actions) for c in classes], axis=1) & mine[:, None]
            V[:, layout.pos(i)] = pos
            V[:, layout.neg(i)] = ~pos & mine[:, None]
            V[:, layout.tp(i)] = sel & pos
    return V, layout


@dataclass(frozen=True)
class Grouping:
    """One attribute (or intersection): its groups, their sizes, the reference group and the
    per-group totals of ``V`` on the data (``point``, G x width) and per resample (``boot``)."""

    name: str
    cols: tuple[str, ...]
    codes: np.ndarray  # (rows,) each row's group
    values: list[tuple]
    labels: list[str]
    rows: np.ndarray  # (G,) rows of the table
    stays: np.ndarray  # (G,) stays
    unit_any: np.ndarray  # (G, width) stays with at least one row of each indicator
    point: np.ndarray
    boot: np.ndarray
    min_stays: int

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def large(self) -> np.ndarray:
        """(G,) the groups assessed for DP and DI."""
        return self.stays >= self.min_stays

    @property
    def ref(self) -> int:
        """The reference group of DI: the most stays, then the most rows, then the first."""
        G = self.n
        return int(np.lexsort((np.arange(G)[::-1], self.rows, self.stays))[-1])

    @property
    def sizes(self) -> dict[str, int]:
        return dict(zip(self.labels, self.stays.tolist()))


def _grouping(recs: pd.DataFrame, cols: tuple[str, ...], stay_idx: np.ndarray, V: np.ndarray, W: np.ndarray,
              min_stays: int, cache: dict | None = None) -> Grouping:
    codes, values, labels = _group_codes(recs, cols, cache)
    rows, stays, unit_any, point, boot = group_totals(stay_idx, codes, len(values), V, W)
    return Grouping(attribute_name(cols), cols, codes, values, labels, rows, stays, unit_any, point, boot, min_stays)


@dataclass(frozen=True)
class PolicyCounts:
    """One policy's totals per group, on the data (``*_pt``, G x C) and per resample (``*_bt``, B x G x C)."""

    n_pt: np.ndarray
    n_bt: np.ndarray
    pos_pt: np.ndarray
    pos_bt: np.ndarray
    neg_pt: np.ndarray
    neg_bt: np.ndarray
    sel_pt: np.ndarray
    sel_bt: np.ndarray
    tp_pt: np.ndarray
    tp_bt: np.ndarray
    pos_stays: np.ndarray  # (G, C) stays with a label-positive row
    neg_stays: np.ndarray

    @classmethod
    def of(cls, g: Grouping, layout: Layout, i: int) -> "PolicyCounts":
        r, pos, neg, sel, tp = layout.rows(i), layout.pos(i), layout.neg(i), layout.sel(i), layout.tp(i)
        return cls(g.point[:, r.start], g.boot[:, :, r.start], g.point[:, pos], g.boot[:, :, pos],
                   g.point[:, neg], g.boot[:, :, neg], g.point[:, sel], g.boot[:, :, sel], g.point[:, tp],
                   g.boot[:, :, tp], g.unit_any[:, pos], g.unit_any[:, neg])
