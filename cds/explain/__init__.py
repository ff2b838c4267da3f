"""Explanations with every recommendation: rule (CART path) ∪ attention ∪ LRP.

See docs/explanations.md for what each part means and how to read it.
"""

from .explanation import RECORD_KEYS, Explainer, Explanation
from .faithfulness import alignment, conditional_impute, deletion_curves
from .lrp import EPSILON, LRPNet, LRPResult, lrp_epsilon, zero_biases
from .ood import OODModel
from .pipeline import ExplainOptions, ExplainResult, explain_run
from .rules import Rule, RuleSet, fidelity, fidelity_by_depth, fit_rules, load_rules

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
