"""Replay samplers for *offline* data: every transition is inserted once, at construction.

``PrioritizedReplay`` is proportional PER (Schaul et al. 2016) on a vectorised sum tree:

* priorities p_i = (|delta_i| + eps)^alpha, new items get the running max priority;
* stratified sampling: the total is cut into ``batch`` equal segments and one uniform
  draw is taken in each (lower variance than i.i.d. draws);
* importance weights w_i = (N P(i))^-beta / max_j w_j with beta annealed linearly from
  ``beta0`` to 1 over ``beta_steps`` calls to ``sample``.

``UniformReplay`` has the same interface (weights are all 1, priorities are ignored).

Online use (``size=0``): the samplers hold ``n`` slots, of which ``size`` are filled;
``add(k)`` fills the next k slots as a ring buffer (overwriting the oldest once full) and
returns their indices, and sampling draws from the filled slots only (N in the PER
weights is the number filled). The caller keeps the transitions at those indices.
All randomness comes from one ``np.random.Generator``. ``state_dict()`` holds numpy
arrays and plain Python scalars/dicts only (safetensors + JSON, never pickle).
"""

from __future__ import annotations

import numpy as np

from .sumtree import SumTree
from .targets import per_importance_weights

ERR_CAPACITY = "replay: {n} transitions exceed the replay capacity {capacity}"
ERR_EMPTY = "replay: no transitions to sample from"
ERR_NONFINITE_TD = "replay: non-finite TD errors (the Q-learning diverged; lower lr or check the rewards)"


def _make_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def _check_size(n: int, capacity: int) -> None:
    if n < 1:
        raise ValueError(ERR_EMPTY)
    if n > capacity:
        raise ValueError(ERR_CAPACITY.format(n=n, capacity=capacity))


class PrioritizedReplay:
    def __init__(
        self,
        n: int,
        *,
        alpha: float = 0.6,
        beta0: float = 0.4,
        beta_steps: int = 100_000,
        eps: float = 1e-6,
        capacity: int = 1_000_000,
        rng: np.random.Generator | int | None = None,
        size: int | None = None,
    ):
        _check_size(n, capacity)
        if beta_steps < 1:
            raise ValueError(f"replay: beta_steps must be >= 1, got {beta_steps}")
        self.n, self.alpha, self.beta0, self.beta_steps, self.eps = int(n), alpha, beta0, int(beta_steps), eps
        self.capacity = int(capacity)
        self.rng = _make_rng(rng)
        self.max_priority = 1.0
        self.t = 0  # number of sample() calls so far (drives the beta schedule)
        self.size, self.next = _check_filled(size, self.n)
        self.tree = SumTree(self.n, np.where(np.arange(self.n) < self.size, self.max_priority, 0.0))

    def add(self, k: int = 1) -> np.ndarray:
        """Fill the next ``k`` slots (ring buffer) at the running max priority; their indices."""
        idx = _ring_slots(self, k)
        self.tree.update(idx, np.full(idx.size, self.max_priority))
        return idx

    @property
    def beta(self) -> float:
        """beta_t = beta0 + (1 - beta0) * min(1, t / beta_steps)."""
        return self.beta0 + (1.0 - self.beta0) * min(1.0, self.t / self.beta_steps)

    def sample(self, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """(idx int64 (batch,), weights float32 (batch,)); advances beta by one step."""
        if self.size < 1:
            raise ValueError(ERR_EMPTY)
        total = self.tree.total
        segment = total / batch
        u = (np.arange(batch) + self.rng.random(batch)) * segment  # one draw per segment
        idx = self.tree.find(u)
        weights = per_importance_weights(self.tree.get(idx), total, self.size, self.beta)
        self.t += 1
        return idx, weights

    def update_priorities(self, idx: np.ndarray, td_abs: np.ndarray) -> None:
        """p_i = (|delta_i| + eps)^alpha."""
        td = np.abs(np.asarray(td_abs, dtype=np.float64))
        if not np.isfinite(td).all():
            raise ValueError(ERR_NONFINITE_TD)
        p = (td + self.eps) ** self.alpha
        self.tree.update(idx, p)
        self.max_priority = max(self.max_priority, float(p.max()))

    def priorities(self) -> np.ndarray:
        return self.tree.leaves()

    def state_dict(self) -> dict:
        out = {
            "kind": "prioritized",
            "n": self.n,
            "t": self.t,
            "max_priority": self.max_priority,
            "priorities": self.tree.leaves(),
            "rng": self.rng.bit_generator.state,
        }
        if self.size != self.n:  # (online, not yet full; offline state dicts keep their keys)
            out.update(size=self.size, next=self.next)
        return out

    def load_state_dict(self, state: dict) -> None:
        _check_state(state, "prioritized", self.n)
        self.size, self.next = int(state.get("size", self.n)), int(state.get("next", 0))
        self.t = int(state["t"])
        self.max_priority = float(state["max_priority"])
        self.tree.set_all(np.asarray(state["priorities"], dtype=np.float64))
        self.rng.bit_generator.state = state["rng"]


class UniformReplay:
    """Uniform sampling with replacement; same interface as ``PrioritizedReplay``."""

    def __init__(
        self,
        n: int,
        *,
        capacity: int = 1_000_000,
        rng: np.random.Generator | int | None = None,
        size: int | None = None,
        **_ignored,
    ):
        _check_size(n, capacity)
        self.n, self.capacity = int(n), int(capacity)
        self.rng = _make_rng(rng)
        self.t = 0
        self.beta = 1.0
        self.size, self.next = _check_filled(size, self.n)

    def add(self, k: int = 1) -> np.ndarray:
        """Fill the next ``k`` slots (ring buffer); their indices."""
        return _ring_slots(self, k)

    def sample(self, batch: int) -> tuple[np.ndarray, np.ndarray]:
        if self.size < 1:
            raise ValueError(ERR_EMPTY)
        idx = self.rng.integers(0, self.size, size=batch, dtype=np.int64)
        self.t += 1
        return idx, np.ones(batch, dtype=np.float32)

    def update_priorities(self, idx: np.ndarray, td_abs: np.ndarray) -> None:
        """No-op: uniform replay ignores priorities."""

    def state_dict(self) -> dict:
        out = {"kind": "uniform", "n": self.n, "t": self.t, "rng": self.rng.bit_generator.state}
        if self.size != self.n:
            out.update(size=self.size, next=self.next)
        return out

    def load_state_dict(self, state: dict) -> None:
        _check_state(state, "uniform", self.n)
        self.size, self.next = int(state.get("size", self.n)), int(state.get("next", 0))
        self.t = int(state["t"])
        self.rng.bit_generator.state = state["rng"]


def _check_state(state: dict, kind: str, n: int) -> None:
    if state.get("kind") != kind:
        raise ValueError(f"replay state is for a {state.get('kind')!r} replay, not {kind!r}")
    if int(state.get("n", -1)) != n:
        raise ValueError(f"replay state holds {state.get('n')} transitions, this replay has {n}")


def _check_filled(size: int | None, n: int) -> tuple[int, int]:
    """(filled slots, next slot to write): all ``n`` filled unless ``size`` says otherwise."""
    if size is None:
        return n, 0
    if not 0 <= size <= n:
        raise ValueError(f"replay: size must be in [0, {n}], got {size}")
    return int(size), int(size) % n


def _ring_slots(replay, k: int) -> np.ndarray:
    if k < 1:
        raise ValueError(f"replay: add needs k >= 1, got {k}")
    idx = (replay.next + np.arange(k, dtype=np.int64)) % replay.n
    replay.next = int((replay.next + k) % replay.n)
    replay.size = min(replay.size + k, replay.n)
    return idx


def online_replay(config, capacity: int):
    """An empty replay of ``capacity`` slots for transitions collected online, of the kind
    ``config`` (a :class:`cds.rl.config.LearnerConfig`) asks for: prioritized with its alpha,
    beta schedule (over ``config.max_steps`` samples) and epsilon, or uniform; seeded with
    ``config.seed``. Fill it with ``add(k)``."""
    rng = np.random.default_rng(config.seed)
    capacity = max(int(capacity), 1)
    if config.prioritized:
        return PrioritizedReplay(capacity, alpha=config.per_alpha, beta0=config.per_beta0,
                                 beta_steps=config.max_steps, eps=config.per_eps, capacity=capacity, size=0, rng=rng)
    return UniformReplay(capacity, capacity=capacity, size=0, rng=rng)


def replay_step(learner, replay, columns, batch_size: int) -> float:
    """One gradient step of ``learner`` on a batch drawn from ``replay`` over the arrays
    ``columns`` = (obs, action, reward, next_obs, terminal), the batch's priorities updated
    with its TD errors; returns the batch loss."""
    idx, w = replay.sample(batch_size)
    out = learner.update(*(c[idx] for c in columns), w)
    replay.update_priorities(idx, out["td_abs"])
    return out["loss"]
