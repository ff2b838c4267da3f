"""Symbolic rules: a CART decision tree distilled from the network's recommendations.

The tree (sklearn's CART, Gini impurity, maximum depth 12, minimum split size 10, as in
the paper's eq. 5) is fitted on replay states in **clinical units** (mmHg, mmol/L, ...)
to the network's shielded greedy actions, so every split reads as a bedside threshold.
With ``viper=True`` each state is weighted by max_a Q(s, a) - min_a Q(s, a) (VIPER,
Bastani et al. 2018): states where the choice matters most count most.

The rule for a state is its decision path, written as conditions on the features, one
per feature (a feature split twice on the way becomes a range), then the leaf's action:

    MeanBP <= 62.5 mmHg AND Arterial_lactate > 3.9 mmol/L -> antibiotics level 3, fluid bolus

with the leaf's support (training states that reach it) and purity (the share of them
whose network action is the leaf's action).

Fidelity = the share of states on which the tree and the network agree.

**Rules of the decision procedure** (``fit_decision_rules``). cds decides in two steps:
the behaviour constraint and the shield leave a set of allowed actions, then the
Q-network prefers one of them. The decision tree reads both: its inputs are the state
and one flag per action, "allowed: <action>" (1 if the action survived both filters), so
a path can say "MeanBP <= 62 mmHg AND allowed: antibiotics level 2, fluid bolus -> ...".
VIPER weights use the Q gap among the allowed actions only (``allowed_viper_weights``);
the depth is chosen on the validation split, and every leaf carries its **held-out
precision** (share of validation states reaching it whose recommendation is the leaf's
action) and **coverage** (share of validation states reaching it). A leaf whose held-out
precision is below ``MIN_PRECISION`` (or that fewer than ``MIN_HELD_OUT`` validation
states reach) is not shown: the explanation abstains ("no rule covers this state at
>= 95 % precision") instead of showing a rule that may disagree.

The tree is stored as JSON (never a pickle): the node arrays (feature, threshold,
children, class distribution, support, purity) plus feature names, units and action
labels. ``load_rules`` rebuilds a predictor from the JSON alone; the walk down the tree
is vectorised numpy and gives sklearn's predictions exactly (inputs are compared as
float32 against the float64 thresholds, as sklearn does).

Length: fitting, the path-to-text writer, the fidelity measures and the JSON form of one
tree, which all read the same fitted sklearn tree.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import CdsLoadError
from ..io import atomic_path, write_json

RULES_FORMAT = "cds-rules"
RULES_VERSION = 1
MAX_DEPTH = 12
MIN_SAMPLES_SPLIT = 10
LEAF = -1
FLAG_PREFIX = "allowed: "  # tree input column: 1 if the action survived the behaviour constraint and the shield
MIN_PRECISION = 0.95  # a leaf is shown only at this held-out precision
MIN_HELD_OUT = 10  # ... and only if at least this many held-out states reach it
VIPER_FLOOR = 0.05  # weight floor (x the mean weight): states with one allowed action still count
ABSTAIN_TEXT = "no rule covers this state at ≥ {pct:.0f} % precision"

ERR_RULES_FORMAT = "{path}: not a cds rules JSON (format {got!r}, expected {want!r})"
ERR_RULES_BAD = "{path}: bad rules JSON: {reason}"
ERR_RULES_SHAPE = "rules: expected states with {n} columns ({names}), got shape {shape}"
ERR_FIT_EMPTY = "fit_rules: no states to fit on"
ERR_FIT_SHAPE = "fit_rules: {what} has {got} rows for {n} states"


# ----------------------------------------------------------------------------- one rule
@dataclass(frozen=True)
class Condition:
    """``lower < feature <= upper`` (either bound may be None) in the feature's unit."""

    feature: str
    unit: str
    lower: float | None = None
    upper: float | None = None

    def holds(self, value: float) -> bool:
        v = float(np.float32(value))
        return (self.lower is None or v > self.lower) and (self.upper is None or v <= self.upper)

    @cached_property
    def text(self) -> str:
        if self.feature.startswith(FLAG_PREFIX) and self.unit == "":  # an allowed-action flag (0/1)
            action = self.feature[len(FLAG_PREFIX) :]
            allowed = self.lower is not None and self.lower >= 0
            return f"“{action}” allowed" if allowed else f"“{action}” not allowed"
        if "=" in self.feature and self.unit == "":  # one-hot column "attr=category"
            attr, cat = self.feature.split("=", 1)
            return f"{attr} = {cat}" if self.lower is not None and self.lower >= 0 else f"{attr} ≠ {cat}"
        u = f" {self.unit}" if self.unit else ""
        if self.lower is not None and self.upper is not None:
            return f"{_num(self.lower)} < {self.feature} ≤ {_num(self.upper)}{u}"
        if self.upper is not None:
            return f"{self.feature} ≤ {_num(self.upper)}{u}"
        return f"{self.feature} > {_num(self.lower)}{u}"

    def to_dict(self) -> dict:
        return {
            "feature": self.feature,
            "unit": self.unit,
            "lower": self.lower,
            "upper": self.upper,
            "text": self.text,
        }


@dataclass(frozen=True)
class Rule:
    """The decision path of one leaf."""

    leaf: int
    conditions: tuple[Condition, ...]
    action: int
    action_label: str
    support: int  # training states that reach the leaf
    purity: float  # share of them whose network action is ``action``
    precision: float | None = None  # held-out: share of validation states at the leaf with ``action``
    coverage: float | None = None  # held-out: share of validation states that reach the leaf
    held_out: int | None = None  # validation states that reach the leaf
    shown: bool = True  # precision >= the tree's min_precision on enough held-out states

    @cached_property
    def text(self) -> str:
        cond = " AND ".join(c.text for c in self.conditions) or "always"
        return f"{cond} → {self.action_label}"

    def to_dict(self) -> dict:
        return dict(self._dict)

    @cached_property
    def _dict(self) -> dict:
        # built once per leaf: every explanation that reaches the leaf copies it (the conditions'
        # dicts are shared between those copies: read them, do not alter them)
        return {
            "text": self.text,
            "conditions": [c.to_dict() for c in self.conditions],
            "action": self.action,
            "action_label": self.action_label,
            "support": self.support,
            "purity": self.purity,
            "precision": self.precision,
            "coverage": self.coverage,
            "held_out": self.held_out,
            "leaf": self.leaf,
        }


def _num(x: float) -> str:
    x = float(x)
    if abs(x) >= 1000:
        return f"{x:.0f}"
    return f"{x:.4g}"


# ----------------------------------------------------------------------------- the tree
@dataclass
class RuleSet:
    """A fitted tree as plain arrays (node i: split ``feature[i] <= threshold[i]`` goes to
    ``left[i]``, else ``right[i]``; leaves have feature -1)."""

    feature: np.ndarray  # int64 (n_nodes,)
    threshold: np.ndarray  # float64 (n_nodes,)
    left: np.ndarray  # int64 (n_nodes,)
    right: np.ndarray  # int64 (n_nodes,)
    value: np.ndarray  # float64 (n_nodes, n_classes): (weighted) class distribution at the node
    classes: np.ndarray  # int64 (n_classes,): the action id of each class column
    support: np.ndarray  # int64 (n_nodes,): training states at the node
    purity: np.ndarray  # float64 (n_nodes,): unweighted share of the node's majority action
    feature_names: tuple[str, ...]
    units: tuple[str, ...]
    action_labels: tuple[str, ...]
    meta: dict = field(default_factory=dict)
    precision: np.ndarray | None = None  # float64 (n_nodes,): held-out precision (NaN: no held-out state)
    held_out: np.ndarray | None = None  # int64 (n_nodes,): held-out states at the node

    def __post_init__(self) -> None:
        self._cache: dict[int, Rule] = {}
        self._leaf_action = self.classes[self.value.argmax(axis=1)]
        self.depth = self._depth()

    # --- the decision procedure
    @property
    def uses_allowed_flags(self) -> bool:
        """The tree reads one "allowed: <action>" flag per action after the state."""
        return bool(self.meta.get("allowed_flags"))

    @property
    def min_precision(self) -> float:
        return float(self.meta.get("min_precision", MIN_PRECISION))

    def shown_leaves(self) -> np.ndarray:
        """bool (n_nodes,): leaves shown to a reader (all, without held-out figures)."""
        if self.precision is None or self.held_out is None:
            return np.ones(len(self.feature), bool)
        with np.errstate(invalid="ignore"):
            return (self.held_out >= int(self.meta.get("min_held_out", MIN_HELD_OUT))) & (
                self.precision >= self.min_precision
            )

    @property
    def abstain_text(self) -> str:
        text = self.__dict__.get("_abstain")
        if text is None:
            text = self.__dict__["_abstain"] = ABSTAIN_TEXT.format(pct=100 * self.min_precision)
        return text

    # --- predicting
    @property
    def n_leaves(self) -> int:
        return int((self.feature == LEAF).sum())

    def _depth(self) -> int:
        depth = np.zeros(len(self.feature), np.int64)
        for i in range(len(self.feature)):  # parents come before children in sklearn's order
            if self.feature[i] != LEAF:
                depth[self.left[i]] = depth[self.right[i]] = depth[i] + 1
        return int(depth.max(initial=0))

    def _check(self, X) -> np.ndarray:
        X = np.asarray(X)
        if X.ndim != 2 or X.shape[1] != len(self.feature_names):
            raise ValueError(
                ERR_RULES_SHAPE.format(
                    n=len(self.feature_names), names=", ".join(self.feature_names), shape=X.shape
                )
            )
        return X.astype(np.float32)  # sklearn compares float32 inputs with float64 thresholds

    def apply(self, X) -> np.ndarray:
        """The leaf each state reaches: int64 (N,). Vectorised walk, one step per level
        (a plain loop for a handful of states, where numpy's per-call cost dominates)."""
        X = self._check(X)
        if len(X) <= 4:
            return np.array([self._walk(row) for row in X.tolist()], dtype=np.int64)
        node = np.zeros(len(X), np.int64)
        rows = np.arange(len(X))
        for _ in range(self.depth):
            f = self.feature[node]
            inner = f != LEAF
            if not inner.any():
                break
            go_left = X[rows, np.maximum(f, 0)] <= self.threshold[node]
            node = np.where(inner, np.where(go_left, self.left[node], self.right[node]), node)
        return node

    def _walk(self, row: list[float]) -> int:
        if not hasattr(self, "_lists"):
            self._lists = (
                self.feature.tolist(),
                self.threshold.tolist(),
                self.left.tolist(),
                self.right.tolist(),
            )
        feature, threshold, left, right = self._lists
        node = 0
        while feature[node] != LEAF:
            node = left[node] if row[feature[node]] <= threshold[node] else right[node]
        return node

    def predict(self, X) -> np.ndarray:
        """The tree's action for each state: int64 (N,)."""
        return self.leaf_actions(self.apply(X))

    def leaf_actions(self, leaves) -> np.ndarray:
        """The majority action of each leaf (as :meth:`apply` gives them): int64 (N,)."""
        return self._leaf_action[np.asarray(leaves, dtype=np.int64)]

    def rules(self, X) -> list[Rule]:
        return [self.rule(int(leaf)) for leaf in self.apply(X)]

    def rule(self, leaf: int) -> Rule:
        """The rule of ``leaf`` (cached): its path's conditions, merged per feature."""
        r = self._cache.get(leaf)
        if r is None:
            r = self._cache[leaf] = self._build_rule(leaf)
        return r

    def _build_rule(self, leaf: int) -> Rule:
        parent = self._parents()
        path = []
        node = leaf
        while node != 0:
            p, went_left = parent[node]
            path.append((p, went_left))
            node = p
        bounds: dict[int, list] = {}
        for p, went_left in reversed(path):
            f, t = int(self.feature[p]), float(self.threshold[p])
            lo_hi = bounds.setdefault(f, [None, None])
            if went_left:
                lo_hi[1] = t if lo_hi[1] is None else min(lo_hi[1], t)
            else:
                lo_hi[0] = t if lo_hi[0] is None else max(lo_hi[0], t)
        conds = tuple(
            Condition(self.feature_names[f], self.units[f], lo, hi) for f, (lo, hi) in bounds.items()
        )
        action = int(self._leaf_action[leaf])
        held = None if self.held_out is None else int(self.held_out[leaf])
        prec = None if self.precision is None or not held else float(self.precision[leaf])
        n_val = int(self.meta.get("n_held_out", 0))
        return Rule(
            leaf=leaf,
            conditions=conds,
            action=action,
            action_label=self.label(action),
            support=int(self.support[leaf]),
            purity=float(self.purity[leaf]),
            precision=prec,
            coverage=None if held is None or not n_val else held / n_val,
            held_out=held,
            shown=bool(self._shown()[leaf]),
        )

    def _shown(self) -> np.ndarray:
        shown = self.__dict__.get("_shown_leaves")
        if shown is None:
            shown = self.__dict__["_shown_leaves"] = self.shown_leaves()
        return shown

    def _parents(self) -> dict[int, tuple[int, bool]]:
        if not hasattr(self, "_parent"):
            self._parent = {}
            for i in np.flatnonzero(self.feature != LEAF):
                self._parent[int(self.left[i])] = (int(i), True)
                self._parent[int(self.right[i])] = (int(i), False)
        return self._parent

    def label(self, action: int) -> str:
        return self.action_labels[action] if 0 <= action < len(self.action_labels) else f"action {action}"

    # --- text and JSON
    def text(self) -> str:
        """Every leaf's rule, one per line, by support (largest first)."""
        leaves = np.flatnonzero(self.feature == LEAF)
        leaves = leaves[np.argsort(-self.support[leaves], kind="stable")]
        head = (
            f"# {self.n_leaves} rules (tree depth {self.depth}) "
            "distilled from the network's recommendations; "
            f"support = training states at the leaf, purity = share of them with the leaf's action"
        )
        lines = [head]
        for leaf in leaves:
            r = self.rule(int(leaf))
            lines.append(f"{r.text}    [support {r.support}, purity {r.purity:.2f}]")
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict:
        return {
            "format": RULES_FORMAT,
            "version": RULES_VERSION,
            "feature_names": list(self.feature_names),
            "units": list(self.units),
            "action_labels": list(self.action_labels),
            "classes": self.classes.tolist(),
            "feature": self.feature.tolist(),
            "threshold": self.threshold.tolist(),
            "left": self.left.tolist(),
            "right": self.right.tolist(),
            "value": self.value.tolist(),
            "support": self.support.tolist(),
            "purity": self.purity.tolist(),
            "meta": self.meta,
            **(
                {}
                if self.precision is None
                else {
                    # NaN (no held-out state at the node) is written as null
                    "precision": [None if p != p else p for p in self.precision.tolist()],
                    "held_out": self.held_out.tolist(),
                }
            ),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def save(self, path: str | os.PathLike, text_path: str | os.PathLike | None = None) -> Path:
        """Write the JSON (atomically) and, with ``text_path``, the rules as text."""
        out = write_json(path, self.to_dict())
        if text_path is not None:
            with atomic_path(text_path) as tmp:
                tmp.write_text(self.text(), encoding="utf-8")
        return out


def load_rules(src: str | os.PathLike | Mapping) -> RuleSet:
    """A ``RuleSet`` from its JSON: a path, a JSON string or the parsed dict."""
    label = "rules"
    if isinstance(src, Mapping):
        d = src
    else:
        text = str(src)
        if isinstance(src, os.PathLike) or not text.lstrip().startswith("{"):
            label = text
            try:
                text = Path(src).read_text(encoding="utf-8")
            except OSError as exc:
                raise CdsLoadError(
                    ERR_RULES_BAD.format(path=label, reason=exc.strerror or str(exc))
                ) from None
            except UnicodeDecodeError:
                raise CdsLoadError(ERR_RULES_BAD.format(path=label, reason="not UTF-8 text")) from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CdsLoadError(ERR_RULES_BAD.format(path=label, reason=f"not JSON ({exc.msg})")) from None
    if not isinstance(d, Mapping) or d.get("format") != RULES_FORMAT:
        got = d.get("format") if isinstance(d, Mapping) else type(d).__name__
        raise CdsLoadError(ERR_RULES_FORMAT.format(path=label, got=got, want=RULES_FORMAT))
    try:
        n = len(d["feature"])
        arrays = {
            "feature": np.asarray(d["feature"], np.int64),
            "threshold": np.asarray(d["threshold"], np.float64),
            "left": np.asarray(d["left"], np.int64),
            "right": np.asarray(d["right"], np.int64),
            "value": np.asarray(d["value"], np.float64).reshape(n, -1),
            "classes": np.asarray(d["classes"], np.int64),
            "support": np.asarray(d["support"], np.int64),
            "purity": np.asarray(d["purity"], np.float64),
        }
        names, units, labels = tuple(d["feature_names"]), tuple(d["units"]), tuple(d["action_labels"])
        meta = dict(d.get("meta", {}))
        held = None
        if "precision" in d or "held_out" in d:
            arrays["precision"] = np.asarray([np.nan if p is None else p for p in d["precision"]], np.float64)
            arrays["held_out"] = held = np.asarray(d["held_out"], np.int64)
    except (KeyError, TypeError, ValueError) as exc:
        reason = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        raise CdsLoadError(ERR_RULES_BAD.format(path=label, reason=reason)) from None
    for name in ("threshold", "left", "right", "support", "purity") + (() if held is None else ("precision", "held_out")):
        if len(arrays[name]) != n:
            raise CdsLoadError(
                ERR_RULES_BAD.format(
                    path=label, reason=f"{name} has {len(arrays[name])} entries for {n} nodes"
                )
            )
    f, left, right, idx = arrays["feature"], arrays["left"], arrays["right"], np.arange(n)
    inner = f != LEAF
    # children come after their parent (sklearn's order): the walk always ends at a leaf
    if (
        n == 0
        or (f[inner] < 0).any()
        or (f[inner] >= len(names)).any()
        or (left[inner] >= n).any()
        or (right[inner] >= n).any()
        or (left[inner] <= idx[inner]).any()
        or (right[inner] <= idx[inner]).any()
    ):
        raise CdsLoadError(ERR_RULES_BAD.format(path=label, reason="a node points outside the tree"))
    if arrays["value"].shape[1] != len(arrays["classes"]) or len(units) != len(names):
        raise CdsLoadError(
            ERR_RULES_BAD.format(path=label, reason="value, classes, units and features disagree")
        )
    rs = RuleSet(**arrays, feature_names=names, units=units, action_labels=labels, meta=meta)
    return rs


# ----------------------------------------------------------------------------- fitting
def viper_weights(q_values: np.ndarray) -> np.ndarray:
    """VIPER sample weights: max_a Q(s, a) - min_a Q(s, a), normalised to mean 1."""
    q = np.asarray(q_values, dtype=np.float64)
    w = q.max(axis=1) - q.min(axis=1)
    m = w.mean()
    return w / m if m > 0 else np.ones_like(w)


def allowed_viper_weights(q_values: np.ndarray, allowed: np.ndarray, *, floor: float = VIPER_FLOOR) -> np.ndarray:
    """VIPER weights over the allowed actions only: max_(a allowed) Q - min_(a allowed) Q,
    normalised to mean 1 and floored at ``floor`` (a state with one allowed action has gap
    0, yet the tree must still learn that its only action is chosen)."""
    q = np.asarray(q_values, dtype=np.float64)
    ok = np.asarray(allowed, dtype=bool)
    hi = np.where(ok, q, -np.inf).max(axis=1)
    lo = np.where(ok, q, np.inf).min(axis=1)
    w = np.where(ok.any(axis=1), hi - lo, 0.0)
    m = w.mean()
    w = w / m if m > 0 else np.ones_like(w)
    return np.maximum(w, floor)


def flag_names(action_labels: Sequence[str]) -> tuple[str, ...]:
    """The tree's allowed-action flag columns, one per action."""
    return tuple(f"{FLAG_PREFIX}{label}" for label in action_labels)


def held_out_figures(rules: "RuleSet", X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(precision, count) per node on held-out states ``X`` with recommendations ``y``:
    count = states whose path passes the node, precision = share of them whose
    recommendation is the node's majority action (NaN where none)."""
    leaves = rules.apply(X)
    n = len(rules.feature)
    count = np.bincount(leaves, minlength=n).astype(np.int64)
    hit = np.bincount(leaves, weights=(rules._leaf_action[leaves] == np.asarray(y)).astype(float), minlength=n)
    # inner nodes: sums over their leaves (children come after parents in sklearn's order)
    for i in range(n - 1, -1, -1):
        if rules.feature[i] != LEAF:
            count[i] = count[rules.left[i]] + count[rules.right[i]]
            hit[i] = np.nan  # an inner node's majority may differ from its leaves': not a rule
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(count > 0, hit / np.maximum(count, 1), np.nan)
    return precision, count


def decision_agreement(rules: "RuleSet", X: np.ndarray, y: np.ndarray) -> dict:
    """How the shown rules agree with the recommendations ``y`` on states ``X``:
    ``shown`` (share of states with a shown rule), ``agree_shown`` (agreement where
    shown), ``agree_overall`` (abstentions counted as misses), ``fidelity`` (every leaf)."""
    leaves = rules.apply(X)
    agree = rules._leaf_action[leaves] == np.asarray(y)
    shown = rules.shown_leaves()[leaves]
    n = len(y)
    return {
        "n": int(n),
        "shown": float(shown.mean()) if n else float("nan"),
        "agree_shown": float(agree[shown].mean()) if shown.any() else float("nan"),
        "agree_overall": float((agree & shown).mean()) if n else float("nan"),
        "fidelity": float(agree.mean()) if n else float("nan"),
    }


def _shown_conditions_median(rules: "RuleSet", X: np.ndarray) -> float | None:
    """The median number of conditions of the shown rule of the states ``X`` (None: none shown)."""
    leaves = rules.apply(X)
    leaves = leaves[rules.shown_leaves()[leaves]]
    if not len(leaves):
        return None
    uniq, count = np.unique(leaves, return_counts=True)
    n = np.array([len(rules.rule(int(leaf)).conditions) for leaf in uniq])
    return float(np.median(np.repeat(n, count)))


def fit_decision_rules(
    train_states: np.ndarray,
    train_actions: np.ndarray,
    val_states: np.ndarray,
    val_actions: np.ndarray,
    *,
    q_values: np.ndarray,
    allowed: np.ndarray,
    feature_names: Sequence[str],
    units: Sequence[str] | None = None,
    action_labels: Sequence[str] | None = None,
    depths: Sequence[int] = tuple(range(3, MAX_DEPTH + 1)),
    min_samples_split: int = MIN_SAMPLES_SPLIT,
    min_precision: float = MIN_PRECISION,
    min_held_out: int = MIN_HELD_OUT,
    seed: int = 0,
) -> RuleSet:
    """The tree of the decision procedure (see the module docstring).

    ``*_states`` are the state columns followed by the allowed-action flags (0/1), as
    ``feature_names`` says; ``allowed`` (N_train, A) gives the VIPER weights. One tree per
    depth in ``depths``; the depth kept is the one whose shown rules agree with the
    recommendation on the most validation states (abstentions count as misses); ties go
    to the shallower tree. The kept tree carries the held-out precision and count of
    every node, and ``meta["depth_selection"]`` the validation figures of every depth.
    """
    weights_q = allowed_viper_weights(q_values, allowed)
    best, table = None, {}
    for d in depths:
        rs = fit_rules(
            train_states,
            train_actions,
            feature_names=feature_names,
            units=units,
            action_labels=action_labels,
            max_depth=int(d),
            min_samples_split=min_samples_split,
            seed=seed,
            sample_weight=weights_q,
        )
        rs.precision, rs.held_out = held_out_figures(rs, val_states, val_actions)
        rs._cache.clear()
        rs.meta.update(
            allowed_flags=True,
            viper="allowed Q gap",
            min_precision=min_precision,
            min_held_out=min_held_out,
            n_held_out=int(len(val_actions)),
        )
        score = decision_agreement(rs, val_states, val_actions)
        table[str(int(d))] = {**score, "n_leaves": rs.n_leaves,
                              "conditions_median": _shown_conditions_median(rs, val_states)}
        if best is None or score["agree_overall"] > best[0] + 1e-12:
            best = (score["agree_overall"], rs)
    rs = best[1]
    rs.meta["depth_selection"] = table
    rs.meta["selected_depth"] = int(rs.meta["max_depth"])
    rs._cache.clear()
    rs.__dict__.pop("_shown_leaves", None)
    rs.__dict__.pop("_abstain", None)
    return rs


def fit_rules(
    states: np.ndarray,
    actions: np.ndarray,
    *,
    feature_names: Sequence[str],
    units: Sequence[str] | None = None,
    action_labels: Sequence[str] | None = None,
    q_values: np.ndarray | None = None,
    viper: bool = False,
    max_depth: int = MAX_DEPTH,
    min_samples_split: int = MIN_SAMPLES_SPLIT,
    seed: int = 0,
    sample_weight: np.ndarray | None = None,
) -> RuleSet:
    """Fit the CART tree to the network's ``actions`` on ``states`` (clinical units).

    ``viper``: weight states by max Q - min Q (needs ``q_values``). Cheap enough (about a
    second for 50,000 states) to be called periodically during training and at the end.
    """
    X = np.asarray(states, dtype=np.float32)
    y = np.asarray(actions, dtype=np.int64)
    if len(X) == 0:
        raise ValueError(ERR_FIT_EMPTY)
    if len(y) != len(X):
        raise ValueError(ERR_FIT_SHAPE.format(what="actions", got=len(y), n=len(X)))
    weights = None
    if viper:
        if q_values is None:
            raise ValueError("fit_rules: viper=True needs q_values")
        if len(q_values) != len(X):
            raise ValueError(ERR_FIT_SHAPE.format(what="q_values", got=len(q_values), n=len(X)))
        weights = viper_weights(q_values)
    if sample_weight is not None:
        weights = np.asarray(sample_weight, dtype=np.float64)
    names = tuple(feature_names)
    if len(names) != X.shape[1]:
        raise ValueError(ERR_RULES_SHAPE.format(n=len(names), names=", ".join(names), shape=X.shape))
    # lazy: sklearn (with scipy) takes ~2 s to import and only fitting needs it; applying a loaded tree is numpy
    from sklearn.tree import DecisionTreeClassifier

    clf = DecisionTreeClassifier(
        criterion="gini", max_depth=max_depth, min_samples_split=min_samples_split, random_state=seed
    )
    clf.fit(X, y, sample_weight=weights)
    t = clf.tree_
    classes = clf.classes_.astype(np.int64)
    value = t.value[:, 0, :].astype(
        np.float64
    )  # as sklearn stores it (class shares); predict takes its argmax
    # unweighted purity: share of each node's training states whose action is the node's majority action
    majority = classes[value.argmax(axis=1)]
    purity = _node_purity(clf, X, y, majority, t.node_count)
    feature = np.where(t.children_left == -1, LEAF, t.feature).astype(np.int64)
    n_actions = int(max(y.max() + 1, len(action_labels) if action_labels is not None else 0))
    labels = (
        tuple(action_labels) if action_labels is not None else tuple(f"action {a}" for a in range(n_actions))
    )
    meta = {
        "criterion": "gini",
        "max_depth": max_depth,
        "min_samples_split": min_samples_split,
        "viper": viper,
        "n_train": int(len(X)),
        "seed": seed,
        "train_fidelity": float((classes[value[clf.apply(X)].argmax(axis=1)] == y).mean()),
    }
    return RuleSet(
        feature=feature,
        threshold=t.threshold.astype(np.float64),
        left=t.children_left.astype(np.int64),
        right=t.children_right.astype(np.int64),
        value=value,
        classes=classes,
        support=t.n_node_samples.astype(np.int64),
        purity=purity,
        feature_names=names,
        units=tuple(units) if units is not None else ("",) * len(names),
        action_labels=labels,
        meta=meta,
    )


def _node_purity(clf, X: np.ndarray, y: np.ndarray, majority: np.ndarray, n_nodes: int) -> np.ndarray:
    path = clf.decision_path(X).tocsc()  # (N, n_nodes): which nodes each state passes
    hits = np.zeros(n_nodes)
    counts = np.asarray(path.sum(axis=0)).ravel()
    rows, cols = path.nonzero()
    np.add.at(hits, cols, y[rows] == majority[cols])
    return hits / np.maximum(counts, 1)


# ----------------------------------------------------------------------------- fidelity
def fidelity(
    tree_actions: np.ndarray, net_actions: np.ndarray, groups: Mapping[str, np.ndarray] | None = None
) -> dict:
    """Agreement of tree and network: ``{"overall", "n", "by_group": {attr: {value: {"fidelity", "n"}}}}``."""
    a, b = np.asarray(tree_actions), np.asarray(net_actions)
    if a.shape != b.shape:
        raise ValueError(f"fidelity: {a.shape} tree actions vs {b.shape} network actions")
    agree = a == b
    out = {
        "overall": float(agree.mean()) if len(agree) else float("nan"),
        "n": int(len(agree)),
        "by_group": {},
    }
    for attr, values in (groups or {}).items():
        values = np.asarray(values).astype(str)
        out["by_group"][attr] = {
            str(v): {"fidelity": float(agree[values == v].mean()), "n": int((values == v).sum())}
            for v in sorted(set(values))
        }
    return out


def fidelity_by_depth(
    train_states,
    train_actions,
    test_states,
    test_actions,
    *,
    depths=range(3, MAX_DEPTH + 1),
    q_values=None,
    viper: bool = False,
    feature_names,
    seed: int = 0,
) -> dict[int, float]:
    """Test fidelity of trees fitted with max_depth = each of ``depths`` (the rest as in ``fit_rules``)."""
    out = {}
    for d in depths:
        rs = fit_rules(
            train_states,
            train_actions,
            feature_names=feature_names,
            q_values=q_values,
            viper=viper,
            max_depth=int(d),
            seed=seed,
        )
        out[int(d)] = float((rs.predict(test_states) == np.asarray(test_actions)).mean())
    return out
