"""The offline data set the learner trains on: one row per (stay, step) transition.

``terminal`` and ``timeout`` are kept apart (as in d3rlpy): ``terminal == 1`` means the
episode really ended (death or discharge) and the target does not bootstrap;
``timeout == True`` means the observation window was cut by the horizon, ``next_obs`` is
a real observation and the target bootstraps from it as usual.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields

import numpy as np

#: field name -> (dtype, number of dimensions; None = 2 or 4 for observations)
_SPEC: dict[str, tuple[np.dtype, int | None]] = {
    "obs": (np.dtype(np.float32), None),
    "action": (np.dtype(np.int64), 1),
    "reward": (np.dtype(np.float32), 1),
    "next_obs": (np.dtype(np.float32), None),
    "terminal": (np.dtype(np.float32), 1),
    "timeout": (np.dtype(np.bool_), 1),
    "behaviour_prob": (np.dtype(np.float32), 1),
    "stay_id": (np.dtype(np.int64), 1),
    "step": (np.dtype(np.int64), 1),
}


@dataclass(frozen=True)
class Transitions:
    """Featurized transitions, one row each. Arrays are not copied; do not mutate them.

    ``obs`` and ``next_obs`` are float32 ``(N, F)`` (or ``(N, C, H, W)`` for image
    observations), already featurized and scaled.
    """

    obs: np.ndarray  # float32 (N, F), already featurized/scaled
    action: np.ndarray  # int64 (N,)
    reward: np.ndarray  # float32 (N,)
    next_obs: np.ndarray  # float32 (N, F)
    terminal: np.ndarray  # float32 (N,) 1.0 = episode ended (death/discharge): no bootstrap
    timeout: np.ndarray  # bool (N,) episode cut by the horizon (next_obs valid, bootstrap)
    behaviour_prob: np.ndarray  # float32 (N,), NaN when unknown
    stay_id: np.ndarray  # int64 (N,)
    step: np.ndarray  # int64 (N,)

    def __post_init__(self) -> None:
        n = None
        for f in fields(self):
            arr = getattr(self, f.name)
            dtype, ndim = _SPEC[f.name]
            if not isinstance(arr, np.ndarray):
                raise ValueError(  # noqa: TRY004 (one error type for all bad input, as the CLI expects)
                    f"Transitions.{f.name}: expected a numpy array, got {type(arr).__name__}"
                )
            if arr.dtype != dtype:
                raise ValueError(f"Transitions.{f.name}: expected dtype {dtype}, got {arr.dtype}")
            if ndim is None:
                if arr.ndim not in (2, 4):
                    raise ValueError(
                        f"Transitions.{f.name}: expected shape (N, F) or (N, C, H, W), got {arr.shape}"
                    )
            elif arr.ndim != ndim:
                raise ValueError(f"Transitions.{f.name}: expected shape (N,), got {arr.shape}")
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise ValueError(f"Transitions.{f.name}: has {arr.shape[0]} rows but obs has {n}")
        if self.next_obs.shape != self.obs.shape:
            raise ValueError(
                f"Transitions.next_obs: shape {self.next_obs.shape} differs from obs shape {self.obs.shape}"
            )
        for name in ("obs", "next_obs", "reward"):
            bad = ~np.isfinite(getattr(self, name))
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise ValueError(f"Transitions.{name}: non-finite value in row {row}")
        if len(self.action) and self.action.min() < 0:
            row = int(np.argmax(self.action < 0))
            raise ValueError(f"Transitions.action: negative action id in row {row}")
        bad = (self.terminal != 0.0) & (self.terminal != 1.0)
        if bad.any():
            raise ValueError(
                f"Transitions.terminal: values must be 0.0 or 1.0, row {int(np.argmax(bad))} "
                f"has {self.terminal[np.argmax(bad)]!r}"
            )
        both = (self.terminal == 1.0) & self.timeout
        if both.any():
            raise ValueError(
                f"Transitions: row {int(np.argmax(both))} is both terminal and timeout; "
                "a timeout bootstraps, a terminal does not"
            )

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def n_features(self) -> int:
        """F for ``(N, F)`` observations, the channel count C for images."""
        return int(self.obs.shape[1])

    def sha256(self) -> str:
        """The identity of the data a learner trains on: sha256 over the shape, dtype and bytes
        of obs, action, reward, next_obs, terminal and timeout (checkpoints and the baseline
        cache of ``cds evaluate`` refuse data with another hash)."""
        h = hashlib.sha256()
        for name in ("obs", "action", "reward", "next_obs", "terminal", "timeout"):
            arr = np.ascontiguousarray(getattr(self, name))
            h.update(f"{name}{arr.shape}{arr.dtype.str}".encode())
            h.update(arr.data)
        return h.hexdigest()

    def subset(self, idx) -> Transitions:
        """Rows ``idx`` (integer indices or a boolean mask) as a new ``Transitions``."""
        idx = np.asarray(idx)
        if idx.size == 0 and idx.dtype != np.bool_:
            idx = idx.astype(np.int64)
        if idx.dtype == np.bool_:
            if idx.shape != (len(self),):
                raise ValueError(
                    f"Transitions.subset: boolean mask of shape {idx.shape}, need ({len(self)},)"
                )
        elif not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(
                f"Transitions.subset: indices must be integers or a boolean mask, got {idx.dtype}"
            )
        return Transitions(**{f.name: np.ascontiguousarray(getattr(self, f.name)[idx]) for f in fields(self)})
