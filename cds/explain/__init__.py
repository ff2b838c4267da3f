"""Explanations with every recommendation: rule (CART path) ∪ attention ∪ LRP.

See docs/explanations.md for what each part means and how to read it.

The names below load on first use (PEP 562), so that ``cds recommend`` and ``cds explain``
import only what they use (no torch, no training code).
"""

from ..lazy import lazy_exports

_WHERE = {
    "RECORD_KEYS": ".explanation",
    "Explainer": ".explanation",
    "Explanation": ".explanation",
    "alignment": ".faithfulness",
    "conditional_impute": ".faithfulness",
    "deletion_curves": ".faithfulness",
    "EPSILON": ".lrp",
    "LRPNet": ".lrp",
    "LRPResult": ".lrp",
    "lrp_epsilon": ".lrp",
    "zero_biases": ".lrp",
    "OODModel": ".ood",
    "ExplainOptions": ".pipeline",
    "ExplainResult": ".pipeline",
    "explain_run": ".pipeline",
    "Rule": ".rules",
    "RuleSet": ".rules",
    "fidelity": ".rules",
    "fidelity_by_depth": ".rules",
    "fit_rules": ".rules",
    "load_rules": ".rules",
}

__all__ = [
    "RECORD_KEYS",
    "Explainer",
    "Explanation",
    "alignment",
    "conditional_impute",
    "deletion_curves",
    "EPSILON",
    "LRPNet",
    "LRPResult",
    "lrp_epsilon",
    "zero_biases",
    "OODModel",
    "ExplainOptions",
    "ExplainResult",
    "explain_run",
    "Rule",
    "RuleSet",
    "fidelity",
    "fidelity_by_depth",
    "fit_rules",
    "load_rules",
]


__getattr__, __dir__ = lazy_exports(__name__, _WHERE, __all__)
