"""Out-of-distribution flag: is this state far from the states the model was trained on?

Mahalanobis distance on the scaled state (the network's input):

    d(x) = sqrt((x - mu)^T S^-1 (x - mu)),   S = Cov(train) + ridge * I

with mu and S from the training states. A state is flagged out of distribution when
d(x) exceeds the ``quantile`` (default 99th percentile) of d over the training states, so
by construction about 1 % of training states are flagged. The ridge keeps S invertible
when columns are collinear (the one-hot columns of a sensitive attribute sum to 1).
Stored as JSON in the run (``ood.json``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CdsLoadError
from ..io import write_json

OOD_FORMAT = "cds-ood"
OOD_VERSION = 1
QUANTILE = 0.99
RIDGE = 1e-3
ERR_OOD_BAD = "{path}: bad OOD model JSON: {reason}"


@dataclass(frozen=True)
class OODModel:
    mean: np.ndarray  # (F,)
    precision: np.ndarray  # (F, F) inverse of the regularised covariance
    threshold: float  # the training distances' quantile
    quantile: float
    n_train: int
    ridge: float = RIDGE
    method: str = "mahalanobis"

    @classmethod
    def fit(cls, states: np.ndarray, *, quantile: float = QUANTILE, ridge: float = RIDGE) -> "OODModel":
        X = np.asarray(states, dtype=np.float64)
        if X.ndim != 2 or len(X) < 2:
            raise ValueError(f"OODModel.fit: need at least 2 states of shape (N, F), got {X.shape}")
        mu = X.mean(axis=0)
        cov = np.cov(X, rowvar=False).reshape(X.shape[1], X.shape[1]) + ridge * np.eye(X.shape[1])
        prec = np.linalg.inv(cov)
        prec = 0.5 * (prec + prec.T)
        d = _distance(X, mu, prec)
        return cls(mu, prec, float(np.quantile(d, quantile)), float(quantile), int(len(X)), float(ridge))

    def distance(self, states: np.ndarray) -> np.ndarray:
        return _distance(np.asarray(states, dtype=np.float64), self.mean, self.precision)

    def is_ood(self, states: np.ndarray) -> np.ndarray:
        return self.distance(states) > self.threshold

    def to_dict(self) -> dict:
        return {
            "format": OOD_FORMAT,
            "version": OOD_VERSION,
            "method": self.method,
            "quantile": self.quantile,
            "threshold": self.threshold,
            "n_train": self.n_train,
            "ridge": self.ridge,
            "mean": self.mean.tolist(),
            "precision": self.precision.tolist(),
        }

    def save(self, path: str | os.PathLike) -> Path:
        return write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict, *, label: str = "ood") -> "OODModel":
        if not isinstance(d, dict) or d.get("format") != OOD_FORMAT:
            raise CdsLoadError(ERR_OOD_BAD.format(path=label, reason=f"format is not {OOD_FORMAT!r}"))
        try:
            mean = np.asarray(d["mean"], np.float64)
            prec = np.asarray(d["precision"], np.float64)
            if prec.shape != (len(mean), len(mean)):
                raise ValueError(f"precision has shape {prec.shape} for {len(mean)} features")
            return cls(
                mean, prec, float(d["threshold"]), float(d["quantile"]), int(d["n_train"]), float(d["ridge"])
            )
        except (KeyError, TypeError, ValueError) as exc:
            reason = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
            raise CdsLoadError(ERR_OOD_BAD.format(path=label, reason=reason)) from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> "OODModel":
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CdsLoadError(ERR_OOD_BAD.format(path=path, reason=type(exc).__name__)) from None
        return cls.from_dict(d, label=str(path))


def _distance(X: np.ndarray, mu: np.ndarray, prec: np.ndarray) -> np.ndarray:
    D = X - mu
    return np.sqrt(np.maximum(((D @ prec) * D).sum(axis=1), 0.0))
