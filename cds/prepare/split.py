"""Split by patient (stay): 70/15/15 train/val/test, stratified by outcome, seeded."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..errors import CdsInputError


@dataclass(frozen=True)
class Split:
    train: np.ndarray  # stay ids, sorted
    val: np.ndarray
    test: np.ndarray

    def of(self, name: str) -> np.ndarray:
        if name not in ("train", "val", "test"):
            raise CdsInputError(f"split must be one of train, val, test; got {name!r}")
        return getattr(self, name)

    def to_dict(self) -> dict[str, list[int]]:
        return {k: [int(x) for x in getattr(self, k)] for k in ("train", "val", "test")}

    @classmethod
    def from_dict(cls, d: dict) -> "Split":
        return cls(*(np.asarray(d[k], dtype=np.int64) for k in ("train", "val", "test")))


def split_stays(stays: pd.DataFrame, *, seed: int = 42, fractions=(0.70, 0.15, 0.15)) -> Split:
    """Stays are split, never rows: one patient's blocks all land in one split."""
    # lazy: scikit-learn costs about a second of import; loading a run for cds explain or recommend needs no split
    from sklearn.model_selection import train_test_split

    ids = stays["stay_id"].to_numpy(np.int64)
    y = stays["outcome"].to_numpy()
    if len(ids) < 10:
        raise CdsInputError(f"a cohort needs at least 10 stays to split train/val/test, got {len(ids)}")
    strat = y if np.bincount(y.astype(int)).min(initial=len(y)) >= 3 and len(np.unique(y)) > 1 else None
    rest_frac = fractions[1] + fractions[2]
    train, rest, _, y_rest = train_test_split(ids, y, test_size=rest_frac, random_state=seed, stratify=strat)
    strat_rest = y_rest if strat is not None and np.bincount(y_rest.astype(int)).min() >= 2 else None
    val, test = train_test_split(rest, test_size=fractions[2] / rest_frac, random_state=seed + 1, stratify=strat_rest)
    return Split(np.sort(train), np.sort(val), np.sort(test))
