"""The featurizer: forward-fill within a stay, fill with train medians, then scale.

It is fitted on the training split only and saved as JSON; recommendation time applies
the saved JSON unchanged. Right-skewed labs are log-transformed before z-scoring.
The state at block t holds only what was charted at or before t (the charting of block t
happens before its action), never the action taken at t.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import CdsInputError, CdsLoadError
from ..io import write_json

FEATURIZER_VERSION = 1
ERR_FEAT_FILE = "{path}: not a cds featurizer JSON ({reason})"
ERR_FEAT_MODEL = "{path}: the featurizer {what} but the model {model}; the run's files do not belong together"
# right-skewed positive variables of the catalog, z-scored on log(x)
LOG_FEATURES = frozenset({"Arterial_lactate", "Creatinine", "BUN", "Total_bili", "INR", "WBC_count",
                          "Glucose", "Urine_output", "Platelets_count"})


@dataclass(frozen=True)
class Featurizer:
    features: tuple[str, ...]
    medians: tuple[float, ...]
    means: tuple[float, ...]  # of the (log-)transformed, filled training values
    stds: tuple[float, ...]
    log: tuple[bool, ...]
    sensitive: tuple[str, ...] = ()  # sensitive attributes added to the state as one-hot columns
    categories: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        """Column names of the state, in order."""
        extra = [f"{a}={c}" for a in self.sensitive for c in self.categories[a]]
        return list(self.features) + extra

    @property
    def n_features(self) -> int:
        return len(self.names)

    # --- fitting ------------------------------------------------------------
    @classmethod
    def fit(cls, timeline: pd.DataFrame, features, *, stays: pd.DataFrame | None = None,
            sensitive=()) -> "Featurizer":
        feats = tuple(features)
        filled = carry_forward(timeline, feats)
        med = np.nanmedian(filled, axis=0)
        med = np.where(np.isnan(med), 0.0, med)
        x = np.where(np.isnan(filled), med, filled)
        log = tuple(f in LOG_FEATURES and bool((x[:, i] > 0).all()) for i, f in enumerate(feats))
        z = _log(x, np.array(log))
        mean, std = z.mean(axis=0), z.std(axis=0)
        std = np.where(std < 1e-8, 1.0, std)
        cats = {}
        if sensitive:
            if stays is None:
                raise ValueError("stays are needed to add sensitive attributes to the state")
            for a in sensitive:
                cats[a] = tuple(sorted(str(v) for v in stays[a].dropna().unique()))
        return cls(feats, tuple(map(float, med)), tuple(map(float, mean)), tuple(map(float, std)), log,
                   tuple(sensitive), cats)

    # --- applying -----------------------------------------------------------
    def clinical(self, timeline: pd.DataFrame) -> np.ndarray:
        """(N, F) values in clinical units: carried forward within a stay, then train medians."""
        self._check_columns(timeline)
        filled = carry_forward(timeline, self.features)
        return np.where(np.isnan(filled), np.asarray(self.medians), filled)

    def scale(self, clinical: np.ndarray, stay_attrs: pd.DataFrame | None = None) -> np.ndarray:
        """Clinical units -> the scaled float32 state the network reads."""
        clinical = np.asarray(clinical, dtype=np.float64)
        z = (_log(clinical, np.array(self.log)) - np.asarray(self.means)) / np.asarray(self.stds)
        if self.sensitive:
            if stay_attrs is None:
                raise CdsInputError(f"the model's state includes sensitive attributes {list(self.sensitive)}: give them")
            cols = [(stay_attrs[a].astype(str).to_numpy()[:, None] == np.asarray(self.categories[a])[None, :])
                    for a in self.sensitive]
            z = np.concatenate([z, *[c.astype(np.float64) for c in cols]], axis=1)
        return z.astype(np.float32)

    def unscale(self, z: np.ndarray) -> np.ndarray:
        """Scaled state -> clinical units (the clinical features only)."""
        z = np.asarray(z, dtype=np.float64)[:, : len(self.features)]
        x = z * np.asarray(self.stds) + np.asarray(self.means)
        logm = np.array(self.log)
        x[:, logm] = np.exp(x[:, logm])
        return x

    def transform(self, timeline: pd.DataFrame, stay_attrs: pd.DataFrame | None = None) -> np.ndarray:
        return self.scale(self.clinical(timeline), stay_attrs)

    def _check_columns(self, df: pd.DataFrame) -> None:
        missing = [f for f in self.features if f not in df.columns]
        if missing:
            raise CdsInputError(f"missing feature column(s) {missing}; the featurizer expects {list(self.features)}")

    # --- persistence --------------------------------------------------------
    def to_dict(self) -> dict:
        return {"version": FEATURIZER_VERSION, "features": list(self.features), "medians": list(self.medians),
                "means": list(self.means), "stds": list(self.stds), "log": list(self.log),
                "sensitive": list(self.sensitive), "categories": {k: list(v) for k, v in self.categories.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "Featurizer":
        """The featurizer of a saved JSON object; every field checked (``CdsLoadError`` names the problem)."""
        if not isinstance(d, dict):
            raise CdsLoadError(f"a JSON {type(d).__name__}, not an object")
        if d.get("version") != FEATURIZER_VERSION:
            raise CdsLoadError(f"featurizer version {d.get('version')!r} is not supported (expected {FEATURIZER_VERSION})")
        missing = [k for k in ("features", "medians", "means", "stds", "log") if k not in d]
        if missing:
            raise CdsLoadError(f"no {', '.join(missing)}")
        feats = _names(d["features"], "features")
        if not feats:
            raise CdsLoadError("features is empty")
        n = len(feats)
        for k in ("medians", "means", "stds", "log"):
            if not isinstance(d[k], list) or len(d[k]) != n:
                got = len(d[k]) if isinstance(d[k], list) else type(d[k]).__name__
                raise CdsLoadError(f"featurizer: {k} has {got} entries for {n} features")
        nums = {k: _finite(d[k], k) for k in ("medians", "means", "stds")}
        bad = [f for f, sd in zip(feats, nums["stds"]) if not sd > 0]
        if bad:
            raise CdsLoadError(f"stds must be positive, got {nums['stds'][feats.index(bad[0])]!r} for {bad[0]!r}")
        if not all(isinstance(x, bool) for x in d["log"]):
            raise CdsLoadError("log must hold true/false for every feature")
        sens = _names(d.get("sensitive", []), "sensitive")
        cats = d.get("categories", {})
        if not isinstance(cats, dict) or set(cats) != set(sens):
            raise CdsLoadError("categories must give the categories of exactly the sensitive attributes")
        cats = {k: _names(v, f"categories[{k!r}]") for k, v in cats.items()}
        return cls(feats, nums["medians"], nums["means"], nums["stds"], tuple(d["log"]), sens, cats)

    def check_model(self, model, *, path: str | Path) -> "Featurizer":
        """Refuse a featurizer whose state is not the one the loaded model reads; returns self."""
        names = model.meta.get("features") if isinstance(getattr(model, "meta", None), dict) else None
        n = model.learner.n_features
        if self.n_features != n:
            raise CdsLoadError(ERR_FEAT_MODEL.format(path=path, what=f"makes {self.n_features} state columns",
                                                     model=f"reads {n}"))
        if names is not None and list(names) != self.names:
            diff = next((a, b) for a, b in zip(self.names, names) if a != b)
            raise CdsLoadError(ERR_FEAT_MODEL.format(path=path, what=f"has column {diff[0]!r}",
                                                     model=f"has {diff[1]!r} in its place"))
        return self

    def save(self, path: str | Path) -> Path:
        return write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "Featurizer":
        try:
            return cls.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CdsLoadError(ERR_FEAT_FILE.format(path=path, reason=exc.__class__.__name__)) from None
        except CdsLoadError as exc:
            raise CdsLoadError(ERR_FEAT_FILE.format(path=path, reason=str(exc))) from None


def _names(value, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(x, str) and x for x in value) or len(set(value)) != len(value):
        raise CdsLoadError(f"{key} must be a list of distinct names")
    return tuple(value)


def _finite(values: list, key: str) -> tuple[float, ...]:
    ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in values)
    if not ok:
        bad = next(x for x in values if not (isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)))
        raise CdsLoadError(f"{key} must be finite numbers, got {bad!r}")
    return tuple(float(x) for x in values)


def _log(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = np.array(x, dtype=np.float64, copy=True)
    if mask.any():
        out[:, mask] = np.log(np.maximum(out[:, mask], 1e-6))
    return out


def carry_forward(timeline: pd.DataFrame, features) -> np.ndarray:
    """Forward-fill each feature within its stay (rows must be sorted by stay, step)."""
    vals = timeline.loc[:, list(features)].to_numpy(np.float64)
    stay = timeline["stay_id"].to_numpy()
    n = len(vals)
    if n == 0:
        return vals
    idx = np.where(~np.isnan(vals), np.arange(n)[:, None], -1)
    start = np.r_[0, np.flatnonzero(stay[1:] != stay[:-1]) + 1]
    first_row = np.repeat(start, np.diff(np.r_[start, n]))
    np.maximum.accumulate(idx, axis=0, out=idx)
    ok = idx >= first_row[:, None]  # the last observed row is in the same stay
    out = np.take_along_axis(vals, np.maximum(idx, 0), axis=0)
    return np.where(ok, out, np.nan)
