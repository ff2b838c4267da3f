"""Fairness audit (fairlearn): demographic parity, equalized odds and disparate impact of
the model's recommendations beside the clinicians' actions, with stay-level bootstrap CIs.

* :func:`audit_frame`: the pure audit of a recommendations table (a JSON-ready dict);
* :func:`audit_recommendations`: the same, with classes and label from the cohort's metadata;
* :func:`audit_run`: `cds audit` (reads a run directory, writes audit.json and the PDF);
* :mod:`cds.fairness.verdict`: the PASS / FAIL / INCONCLUSIVE rule, as small pure functions.
"""

from .audit import METRIC_DEFINITIONS, SCHEMA, attribute_sets, audit_frame
from .classes import ActionClass, classes_for, per_action_classes, sepsis_classes
from .report import audit_context, write_audit_pdf
from .run import AuditResult, audit_recommendations, audit_run
from .verdict import (
    AMPLIFIES,
    FAIL,
    INCONCLUSIVE,
    INHERITS,
    PASS,
    REDUCES,
    SIMILAR,
    Thresholds,
    ci_verdict,
    combine,
    compare_effect,
    judge,
)

__all__ = [
    "AMPLIFIES",
    "FAIL",
    "INCONCLUSIVE",
    "INHERITS",
    "METRIC_DEFINITIONS",
    "PASS",
    "REDUCES",
    "SCHEMA",
    "SIMILAR",
    "ActionClass",
    "AuditResult",
    "Thresholds",
    "attribute_sets",
    "audit_context",
    "audit_frame",
    "audit_recommendations",
    "audit_run",
    "ci_verdict",
    "classes_for",
    "combine",
    "compare_effect",
    "judge",
    "per_action_classes",
    "sepsis_classes",
    "write_audit_pdf",
]
