"""Cohort -> (split, featurizer, train/val/test transitions)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..cohort.store import Cohort
from ..rl.transitions import Transitions
from .featurizer import Featurizer
from .split import Split, split_stays


def build_transitions(timeline: pd.DataFrame, featurizer: Featurizer, stays: pd.DataFrame | None = None) -> Transitions:
    """One transition per timeline row; ``timeline`` holds whole stays, sorted by (stay, step).

    next_obs is the next row's state. At a terminal row it is unused; at a timeout row the
    stay's last charted state stands in for the state at the horizon (no later charting exists).
    """
    tl = timeline.sort_values(["stay_id", "step"], kind="stable").reset_index(drop=True)
    attrs = None
    if featurizer.sensitive:
        attrs = tl[["stay_id"]].merge(stays, on="stay_id", how="left")
    obs = featurizer.transform(tl, attrs)
    stay = np.array(tl["stay_id"], dtype=np.int64)  # own, writable copies (Parquet buffers are read-only)
    last = np.r_[stay[1:] != stay[:-1], True]
    nxt = np.minimum(np.arange(len(tl)) + 1, len(tl) - 1)
    next_obs = np.where(last[:, None], obs, obs[nxt])
    return Transitions(
        obs=obs,
        action=np.array(tl["action"], dtype=np.int64),
        reward=np.array(tl["reward"], dtype=np.float32),
        next_obs=next_obs.astype(np.float32),
        terminal=np.array(tl["terminal"], dtype=bool).astype(np.float32),
        timeout=np.array(tl["timeout"], dtype=bool),
        behaviour_prob=np.array(tl["behaviour_prob"], dtype=np.float32),
        stay_id=stay,
        step=np.array(tl["step"], dtype=np.int64),
    )


@dataclass(frozen=True)
class Prepared:
    split: Split
    featurizer: Featurizer
    train: Transitions
    val: Transitions
    test: Transitions

    def of(self, name: str) -> Transitions:
        return getattr(self, name)


def prepare(cohort: Cohort, *, seed: int = 42, include_sensitive: bool = False) -> Prepared:
    split = split_stays(cohort.stays, seed=seed)
    tl = cohort.timeline
    parts = {k: tl[tl["stay_id"].isin(split.of(k))] for k in ("train", "val", "test")}
    sens = tuple(a for a in cohort.sensitive if a in cohort.stays) if include_sensitive else ()
    feat = Featurizer.fit(parts["train"], cohort.features, stays=cohort.stays, sensitive=sens)
    tr = {k: build_transitions(v, feat, cohort.stays) for k, v in parts.items()}
    return Prepared(split, feat, tr["train"], tr["val"], tr["test"])
