"""One explanation per recommendation: rule ∪ attention ∪ relevance (Algorithm 1, step 13).

``Explainer.explain(states)`` takes a batch of states in clinical units and returns one
:class:`Explanation` per state:

- ``action`` / ``action_label`` / ``q_values``: the recommendation (greedy Q over the
  allowed actions, after the safety shield) and Q(s, .) of every action;
- ``rule``: the distilled tree's decision path for the state (clinical units), its
  action, support and purity, and whether the tree agrees with the network;
- ``attention``: where the model looked: the [CLS] token's attention over the feature
  tokens, averaged over heads (rollout over layers), summing to 1;
- ``relevance``: epsilon-LRP of Q(s, a) onto the input features, plus the share the biases
  absorbed (``bias_relevance = Q(s, a) - sum_i R_i``);
- ``shield``: the network's unshielded choice, whether the shield changed it and the rules
  that choice breaks;
- ``ood``: Mahalanobis distance of the state to the training states and the flag;
- ``latency_ms``: wall time of the explanation (a batch's time divided by its size).

``to_dict()`` gives exactly those nine keys, JSON-ready.

Length: the ``Explanation`` record, its JSON and text forms and the batched ``Explainer``
are one contract, read by the CLI, the reports, the evaluation and the vehicle domain.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from safetensors import safe_open

from ..cohort.catalog import ACTION_LABELS, BY_NAME, N_ACTIONS
from ..policy import ModelPolicy
from ..runs import load_policy, verify_artifacts
from ..simulator.safety import RULE_NAMES, SAFETY_RULES
from .lrp import EPSILON, LRPNet
from .ood import OODModel
from .rules import Rule, RuleSet, load_rules

TOP_K = 5
RECORD_KEYS = (
    "action",
    "action_label",
    "q_values",
    "rule",
    "attention",
    "relevance",
    "shield",
    "ood",
    "latency_ms",
)
ATTENTION_MEANING = (
    "where the model looked (the [CLS] token's attention over the features); not proof of cause"
)
LRP_RULE = (
    "epsilon rule (eq. 7, eps on the sign of z) on every linear layer; attention probabilities and the "
    "LayerNorm scale held constant (Ali et al. 2022)"
)
ERR_STATE_SHAPE = "explain: expected states with {n} clinical features ({names}), got shape {shape}"
_RULE_TEXT = {r.name: r.text for r in SAFETY_RULES}


def feature_units(names: Sequence[str]) -> tuple[str, ...]:
    """Catalog units of the features (one-hot and unknown columns: "")."""
    return tuple(BY_NAME[n].unit if n in BY_NAME else "" for n in names)


@dataclass(frozen=True)
class _Context:
    """What every explanation of one explainer shares (names, units, labels)."""

    names: tuple[str, ...]  # network input columns: clinical features, then one-hot columns
    units: tuple[str, ...]
    n_clinical: int
    action_labels: tuple[str, ...]
    top_k: int
    eps: float

    def label(self, a: int) -> str:
        return self.action_labels[a] if 0 <= a < len(self.action_labels) else f"action {a}"


ExplanationContext = _Context  # the public name, for explainers of other domains (cds.vehicle)


def _top(ctx: _Context, scores: np.ndarray, values: np.ndarray, key: str, order) -> list[dict]:
    s, v = scores.tolist(), values.tolist()
    return [{"feature": ctx.names[i], key: s[i], "value": v[i], "unit": ctx.units[i]} for i in order]


def top_order(scores: np.ndarray, k: int, *, by_abs: bool) -> np.ndarray:
    """(N, k) column indices of the k largest scores per row (|scores| with ``by_abs``)."""
    s = np.abs(scores) if by_abs else scores
    return np.argsort(-s, axis=1, kind="stable")[:, :k]


@dataclass
class RuleMatch:
    rule: Rule
    agrees: bool  # the tree's action is the recommendation

    def to_dict(self) -> dict:
        return {**self.rule.to_dict(), "agrees_with_model": self.agrees}


@dataclass
class AttentionWeights:
    weights: np.ndarray  # (F,) sums to 1
    method: str  # "cls" (one layer) or "rollout"
    values: np.ndarray = field(repr=False)  # the state (clinical units; one-hot columns 0/1)
    ctx: _Context = field(repr=False)
    order: list[int] | None = field(default=None, repr=False)  # the top-k columns, largest first

    def top(self) -> list[dict]:
        order = (
            self.order
            if self.order is not None
            else top_order(self.weights[None], self.ctx.top_k, by_abs=False)[0]
        )
        return _top(self.ctx, self.weights, self.values, "weight", order)

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "meaning": ATTENTION_MEANING,
            "weights": dict(zip(self.ctx.names, self.weights.tolist())),
            "top": self.top(),
        }


@dataclass
class Relevance:
    values: np.ndarray  # (F,) R_i for Q(s, a)
    q_value: float  # Q(s, a): the relevance put in at the top
    state: np.ndarray = field(repr=False)
    ctx: _Context = field(repr=False)
    order: list[int] | None = field(default=None, repr=False)  # the top-k columns by |R|

    @property
    def bias_relevance(self) -> float:
        """Q(s, a) - sum_i R_i: absorbed by the biases, the [CLS] token and eps."""
        return float(self.q_value - self.values.sum())

    @property
    def bias_share(self) -> float | None:
        return self.bias_relevance / self.q_value if self.q_value != 0 else None

    def top(self) -> list[dict]:
        order = (
            self.order
            if self.order is not None
            else top_order(self.values[None], self.ctx.top_k, by_abs=True)[0]
        )
        return _top(self.ctx, self.values, self.state, "relevance", order)

    def to_dict(self) -> dict:
        values = self.values.tolist()
        total = float(sum(values))
        bias = float(self.q_value) - total
        return {
            "target": "Q(s, a)",
            "q_value": float(self.q_value),
            "method": "LRP",
            "rule": LRP_RULE,
            "epsilon": self.ctx.eps,
            "per_feature": dict(zip(self.ctx.names, values)),
            "top": self.top(),
            "sum": total,
            "bias_relevance": bias,
            "bias_share": bias / self.q_value if self.q_value != 0 else None,
        }


@dataclass
class ShieldInfo:
    enabled: bool
    greedy_action: int  # the network's choice before the shield
    greedy_label: str
    overridden: bool
    violations: tuple[str, ...]  # safety rules the greedy action breaks
    masked_actions: tuple[int, ...]  # actions the shield ruled out in this state
    rule_texts: Mapping[str, str] | None = None  # rule name -> text (default: the clinical rules)

    def to_dict(self) -> dict:
        texts = _RULE_TEXT if self.rule_texts is None else self.rule_texts
        return {
            "enabled": self.enabled,
            "greedy_action": self.greedy_action,
            "greedy_label": self.greedy_label,
            "overridden": self.overridden,
            "violations": [{"rule": v, "text": texts.get(v, v)} for v in self.violations],
            "masked_actions": list(self.masked_actions),
        }


@dataclass
class OODInfo:
    distance: float
    threshold: float
    quantile: float
    is_ood: bool
    method: str = "mahalanobis"

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "distance": self.distance,
            "threshold": self.threshold,
            "quantile": self.quantile,
            "is_ood": self.is_ood,
        }


@dataclass
class Explanation:
    """The explanation of one recommendation (see the module docstring)."""

    action: int
    action_label: str
    q_values: np.ndarray  # (A,)
    rule: RuleMatch | None
    attention: AttentionWeights | None
    relevance: Relevance
    shield: ShieldInfo
    ood: OODInfo | None
    latency_ms: float
    state: np.ndarray = field(repr=False)  # the state: clinical units, then one-hot columns

    @property
    def features(self) -> tuple[str, ...]:
        return self.relevance.ctx.names

    def state_dict(self) -> dict[str, float]:
        return dict(zip(self.features, self.state.tolist()))

    def to_dict(self) -> dict:
        return {
            "action": int(self.action),
            "action_label": self.action_label,
            "q_values": self.q_values.tolist(),
            "rule": None if self.rule is None else self.rule.to_dict(),
            "attention": None if self.attention is None else self.attention.to_dict(),
            "relevance": self.relevance.to_dict(),
            "shield": self.shield.to_dict(),
            "ood": None if self.ood is None else self.ood.to_dict(),
            "latency_ms": float(self.latency_ms),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def text(self) -> str:
        """A few lines a clinician can read."""
        q = float(self.q_values[self.action])
        lines = [f"recommendation: {self.action_label} (action {self.action}, Q = {q:.3f})"]
        if self.rule is None:
            lines.append("  rule: (no rules.json in this run)")
        else:
            r = self.rule.rule
            agree = (
                "agrees with the model"
                if self.rule.agrees
                else f"the tree says {r.action_label}: it disagrees"
            )
            lines.append(f"  rule ({agree}; support {r.support}, purity {r.purity:.2f}):")
            lines.append(f"    {r.text}")
        if self.attention is not None:
            top = ", ".join(f"{t['feature']} {100 * t['weight']:.0f}%" for t in self.attention.top())
            lines.append(f"  where the model looked (attention): {top}")
        rel = ", ".join(f"{t['feature']} = {_value(t)} ({t['relevance']:+.3f})" for t in self.relevance.top())
        lines.append(
            f"  relevance for Q(s, a) (LRP-ε): {rel}; "
            f"all features sum to {self.relevance.values.sum():+.3f}, "
            f"biases absorb {self.relevance.bias_relevance:+.3f}"
        )
        s = self.shield
        if not s.enabled:
            lines.append("  safety shield: off")
        elif s.overridden:
            lines.append(
                f"  safety shield: overrode the model's first choice ({s.greedy_label}), which breaks "
                f"{', '.join(s.violations) or 'a safety rule'}"
            )
        else:
            lines.append("  safety shield: the model's choice breaks no safety rule")
        if self.ood is not None:
            o = self.ood
            verdict = "YES: far from the training data, treat with caution" if o.is_ood else "no"
            lines.append(
                f"  out of distribution: {verdict} (Mahalanobis {o.distance:.2f}; threshold {o.threshold:.2f}"
                f" = {100 * o.quantile:.0f}th percentile of training states)"
            )
        return "\n".join(lines)


def _value(t: dict) -> str:
    u = f" {t['unit']}" if t["unit"] else ""
    return f"{t['value']:.4g}{u}"


class Explainer:
    """Explains the recommendations of a ``ModelPolicy`` (batched).

    ``rules``: the distilled tree (None: no rule in the explanation); ``ood``: the fitted
    OOD model (None: no flag). The network's weights are snapshotted at construction;
    call ``refresh()`` after they change (e.g. when explaining during training).
    """

    def __init__(
        self,
        policy,
        *,
        rules: RuleSet | None = None,
        ood: OODModel | None = None,
        action_labels: Sequence[str] | None = None,
        top_k: int = TOP_K,
        eps: float = EPSILON,
    ):
        self.policy = policy
        self.featurizer = policy.featurizer
        self.rules, self.ood = rules, ood
        self.eps = eps
        names = tuple(self.featurizer.names)
        n_actions = policy.n_actions
        if action_labels is None:
            if rules is not None and len(rules.action_labels) == n_actions:
                action_labels = rules.action_labels
            elif n_actions == N_ACTIONS:
                action_labels = ACTION_LABELS
            else:
                action_labels = [f"action {a}" for a in range(n_actions)]
        self.ctx = _Context(
            names,
            feature_units(names),
            len(self.featurizer.features),
            tuple(action_labels),
            int(top_k),
            float(eps),
        )
        if rules is not None and tuple(rules.feature_names) != names:
            raise ValueError(
                f"the rules were fitted on {list(rules.feature_names)}, the model reads {list(names)}"
            )
        self.refresh()

    def refresh(self) -> None:
        """Snapshot the network's weights (again)."""
        self.lrp = LRPNet(self.policy.learner.online, eps=self.eps)
        self.method = "rollout" if self.lrp.has_attention and len(self.lrp.blocks) > 1 else "cls"
        # the policy's own decision logic (allowed actions, shield), fed with the Q-values of
        # the explanation's forward pass instead of a second forward through the network
        self._q = _GivenQ(self.policy.learner)
        self._decider = ModelPolicy(self._q, self.featurizer, shield=bool(self.policy.shield))

    @classmethod
    def from_run(cls, run_dir: str | Path, *, shield: bool | None = None, top_k: int = TOP_K) -> "Explainer":
        """The explainer of a run: its policy, and ``rules.json`` / ``ood.json`` if the run has them."""
        run_dir = Path(run_dir)
        policy, manifest = load_policy(run_dir, shield=shield)
        paths = verify_artifacts(run_dir, manifest, ("rules", "ood"))  # missing or changed: refused
        rules, ood = load_rules(paths["rules"]), OODModel.load(paths["ood"])
        labels = _model_action_labels(run_dir / manifest["artifacts"]["model"])
        return cls(policy, rules=rules, ood=ood, action_labels=labels, top_k=top_k)

    # ------------------------------------------------------------------ states
    def decide(self, clinical: np.ndarray, scaled: np.ndarray):
        """The policy's decision (``cds.policy.Decision``), Q-values from the snapshot."""
        self._q.q = self.lrp.forward(scaled).q_values
        try:
            return self._decider.decide(clinical, scaled)
        finally:
            self._q.q = None

    def decide_and_relevance(self, clinical: np.ndarray, scaled: np.ndarray):
        """(Decision, LRPResult for the recommended actions) from one forward pass."""
        fwd = self.lrp.forward(scaled)
        self._q.q = fwd.q_values
        try:
            dec = self._decider.decide(clinical, scaled)
        finally:
            self._q.q = None
        return dec, self.lrp.relevance(fwd, dec.actions, attention=True)

    def rule_inputs(self, clinical: np.ndarray, scaled: np.ndarray) -> np.ndarray:
        """The tree's input: clinical features in clinical units, then the one-hot columns."""
        nc = self.ctx.n_clinical
        if scaled.shape[1] == nc:
            return clinical
        return np.concatenate([clinical, scaled[:, nc:]], axis=1)

    def explain(
        self, clinical: np.ndarray, *, scaled: np.ndarray | None = None, stay_attrs=None
    ) -> list[Explanation]:
        """Explain the recommendation for each state (rows of ``clinical``, clinical units)."""
        t0 = time.perf_counter()
        clinical = np.asarray(clinical, dtype=np.float64)
        nc = self.ctx.n_clinical
        if clinical.ndim != 2 or clinical.shape[1] != nc:
            raise ValueError(
                ERR_STATE_SHAPE.format(n=nc, names=", ".join(self.featurizer.features), shape=clinical.shape)
            )
        if scaled is None:
            scaled = self.featurizer.scale(clinical, stay_attrs)
        dec, lrp = self.decide_and_relevance(clinical, scaled)
        state = self.rule_inputs(clinical, scaled)
        tree_leaf = self.rules.apply(state) if self.rules is not None else None
        ood_d = self.ood.distance(scaled) if self.ood is not None else None
        n = len(clinical)
        ctx = self.ctx
        actions, greedy, overridden = dec.actions.tolist(), dec.greedy.tolist(), dec.overridden.tolist()
        target = lrp.target.tolist()
        shield_on = bool(self.policy.shield)
        viol = dec.violations.tolist() if shield_on else None
        unsafe = dec.unsafe.tolist() if shield_on else None
        rel_order = top_order(lrp.relevance, ctx.top_k, by_abs=True).tolist()
        att_order = (
            top_order(lrp.attention, ctx.top_k, by_abs=False).tolist() if lrp.attention is not None else None
        )
        leaves = tree_leaf.tolist() if tree_leaf is not None else None
        ood_d = ood_d.tolist() if ood_d is not None else None
        out = []
        for i in range(n):
            a = actions[i]
            rule, att = rule_and_attention(self.rules, leaves, lrp, i, a, self.method, state[i], ctx, att_order)
            if shield_on:
                v, u = viol[i], unsafe[i]
                broken = tuple(RULE_NAMES[j] for j in range(len(v)) if v[j])
                shield = ShieldInfo(
                    True,
                    greedy[i],
                    ctx.label(greedy[i]),
                    overridden[i],
                    broken,
                    tuple(j for j in range(len(u)) if u[j]),
                )
            else:
                shield = ShieldInfo(False, greedy[i], ctx.label(greedy[i]), overridden[i], (), ())
            ood = None
            if ood_d is not None:
                ood = OODInfo(ood_d[i], self.ood.threshold, self.ood.quantile, ood_d[i] > self.ood.threshold)
            out.append(
                Explanation(
                    a,
                    ctx.label(a),
                    dec.q_values[i],
                    rule,
                    att,
                    Relevance(lrp.relevance[i], target[i], state[i], ctx, rel_order[i]),
                    shield,
                    ood,
                    0.0,
                    state[i],
                )
            )
        ms = (time.perf_counter() - t0) * 1e3 / max(n, 1)
        for e in out:
            e.latency_ms = ms
        return out


def rule_and_attention(rules, leaves, lrp, i: int, action: int, method: str, values, ctx, att_order):
    """The rule match and attention weights of state ``i`` of a batch (None where absent)."""
    rule = None
    if leaves is not None:
        r = rules.rule(leaves[i])
        rule = RuleMatch(r, r.action == action)
    att = None
    if att_order is not None:
        att = AttentionWeights(lrp.attention[i], method, values, ctx, att_order[i])
    return rule, att


class _GivenQ:
    """Stands in for the learner inside ``ModelPolicy.decide``: Q-values computed already,
    the allowed actions (behaviour constraint) from the real learner."""

    def __init__(self, learner):
        self.learner = learner
        self.n_actions = learner.n_actions
        self.q: np.ndarray | None = None

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        if self.q is None or len(self.q) != len(obs):
            raise RuntimeError("_GivenQ: no Q-values for these states")
        return self.q

    def allowed_actions(self, obs: np.ndarray, mask=None):
        return self.learner.allowed_actions(obs, mask)


def _model_action_labels(model_path: Path) -> list[str] | None:
    """The action labels saved in the model's safetensors metadata (None if absent)."""
    try:
        with safe_open(str(model_path), framework="np") as f:
            meta = json.loads((f.metadata() or {}).get("meta", "{}"))
    except (OSError, ValueError):
        return None
    labels = meta.get("action_labels")
    return list(labels) if isinstance(labels, list) else None
