"""`cds audit --run RUN`: audit a run directory's recommendations and write audit.json + a PDF."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .. import __version__
from ..cohort.store import read_meta
from ..errors import CdsInputError
from ..io import write_json
from ..runs import read_manifest, resolve_run, verify_artifacts, write_manifest
from .audit import audit_frame
from .classes import classes_for
from .report import write_audit_pdf
from .verdict import Thresholds

POLICY_COLUMNS = {"model": "recommended_action", "clinician": "clinician_action"}
POLICY_CHOICES = ("model", "clinician", "both")
LABEL_COLUMN = "oracle_action"
DEFAULT_PDF = Path("reports") / "audit.pdf"
DEFAULT_JSON = "audit.json"
KNOWN_COLUMNS = {"stay_id", "step", "clinician_action", "recommended_action", "greedy_action", "oracle_action",
                 "shield_overridden", "clinician_unsafe", "recommended_unsafe", "behaviour_prob", "reward", "outcome"}

ERR_SENSITIVE = "--sensitive {value!r} is not a sensitive attribute of run {run}; valid: {choices}"
ERR_SENSITIVE_EMPTY = "--sensitive is empty; valid: {choices}"
ERR_POLICY = "--policy {value!r} is not one of {choices}"
ERR_NO_RECS = "run {run}: no recommendations table at {path} (was the run trained to the end?)"
ERR_BAD_RECS = "run {run}: cannot read {path}: {reason}"
ERR_NO_ATTRS = "run {run}: the recommendations table holds no sensitive attribute to audit"
NO_ORACLE = ("the cohort ({kind}) has no oracle: an imported cohort carries no 'needs treatment' label, "
             "so equalized odds cannot be computed")


@dataclass(frozen=True)
class AuditResult:
    audit: dict
    json_path: Path
    pdf_path: Path | None


def _cohort_meta(manifest: dict) -> dict | None:
    path = manifest.get("cohort", {}).get("path")
    if not path:
        return None
    try:
        return read_meta(path)[1]
    except (CdsInputError, OSError, ValueError):
        return None


def sensitive_choices(recs: pd.DataFrame, meta: dict | None) -> list[str]:
    """The run's sensitive attributes: the cohort's, as far as the table holds them."""
    if meta and meta.get("sensitive"):
        return [a for a in meta["sensitive"] if a in recs.columns]
    return [c for c in recs.columns
            if c not in KNOWN_COLUMNS and not str(c).startswith("q_") and _is_categorical(recs[c])]


def _is_categorical(s: pd.Series) -> bool:
    return (s.dtype == object or isinstance(s.dtype, (pd.StringDtype, pd.CategoricalDtype))
            or s.dtype.kind in "SU")


def parse_sensitive(value: str | Sequence[str] | None, choices: Sequence[str], run: str) -> list[str]:
    """``"gender,race"`` -> ``["gender", "race"]``, each checked against ``choices``."""
    if value is None:
        return list(choices)
    items = [v.strip() for v in (value.split(",") if isinstance(value, str) else value)]
    items = [v for v in items if v]
    if not items:
        raise CdsInputError(ERR_SENSITIVE_EMPTY.format(choices=", ".join(choices)))
    for v in items:
        if v not in choices:
            raise CdsInputError(ERR_SENSITIVE.format(value=v, run=run, choices=", ".join(choices)))
    return list(dict.fromkeys(items))


def policy_columns(policy: str) -> dict[str, str]:
    if policy not in POLICY_CHOICES:
        raise CdsInputError(ERR_POLICY.format(value=policy, choices=", ".join(POLICY_CHOICES)))
    if policy == "both":
        return dict(POLICY_COLUMNS)
    return {policy: POLICY_COLUMNS[policy]}


def load_recommendations(run_dir: Path, manifest: dict) -> pd.DataFrame:
    rel = manifest.get("artifacts", {}).get("recommendations", "recommendations.parquet")
    path = run_dir / rel
    if not path.exists():
        raise CdsInputError(ERR_NO_RECS.format(run=manifest.get("run_id", run_dir.name), path=path))
    if "recommendations" in manifest.get("artifacts", {}):
        verify_artifacts(run_dir, manifest, ["recommendations"])  # changed since training: refused
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file is bad input, not a crash
        raise CdsInputError(ERR_BAD_RECS.format(run=manifest.get("run_id"), path=path,
                                                reason=f"{type(exc).__name__}: {exc}")) from None


def audit_recommendations(recs: pd.DataFrame, *, meta: dict | None = None, kind: str | None = None,
                          sensitive: Sequence[str] | None = None, policy: str = "both", scope: dict | None = None,
                          n_boot: int = 1000, seed: int = 0, thresholds: Thresholds | None = None,
                          intersections="pairs") -> dict:
    """The audit of a recommendations table, with classes, label and attributes taken from the
    cohort's metadata (``cohort.json``): what the training pipeline calls before the manifest exists."""
    kind = kind or (meta or {}).get("kind")
    attrs = list(sensitive) if sensitive is not None else sensitive_choices(recs, meta)
    actions = (meta or {}).get("actions", {})
    n_actions = int(actions.get("n") or sum(1 for c in recs.columns if str(c).startswith("q_")))
    classes = classes_for(n_actions, actions.get("labels"), kind)
    label = LABEL_COLUMN if LABEL_COLUMN in recs.columns else None
    return audit_frame(recs, sensitive=attrs, policy_col=policy_columns(policy), label_col=label, classes=classes,
                       intersections=intersections, thresholds=thresholds, n_boot=n_boot, seed=seed,
                       label_missing_reason=None if label else NO_ORACLE.format(kind=kind or "unknown"),
                       synthetic=kind == "synthetic", scope={**(scope or {}), "actions": n_actions})


def audit_run(run: str | os.PathLike, *, sensitive: str | Sequence[str] | None = None, policy: str = "both",
              pdf_path: str | os.PathLike | None = None, json_path: str | os.PathLike | None = None,
              write_pdf: bool = True, update_manifest: bool = True, n_boot: int = 1000, seed: int = 0,
              thresholds: Thresholds | None = None, intersections="pairs") -> AuditResult:
    """Audit a run directory (or ``latest``): writes ``<run>/audit.json`` and the PDF
    (default ``<run>/reports/audit.pdf``), and records both in the manifest's artifacts."""
    policy_columns(policy)  # a bad --policy fails before anything is read
    run_dir = resolve_run(run)
    manifest = read_manifest(run_dir)
    run_id = manifest.get("run_id", run_dir.name)
    recs = load_recommendations(run_dir, manifest)
    meta = _cohort_meta(manifest)
    choices = sensitive_choices(recs, meta)
    if not choices:
        raise CdsInputError(ERR_NO_ATTRS.format(run=run_id))
    attrs = parse_sensitive(sensitive, choices, run_id)
    train_cfg = manifest.get("config", {}).get("train", {})
    cohort = manifest.get("cohort", {})
    kind = (meta or {}).get("kind") or cohort.get("kind")
    scope = {"run_id": run_id, "run_path": str(run_dir.resolve()),
             "cohort": {"name": cohort.get("name"), "kind": kind, "sha256": cohort.get("sha256"),
                        "path": cohort.get("path")},
             "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "code_version": __version__,
             "run_code_version": manifest.get("code_version"), "run_created": manifest.get("created"),
             "algo": train_cfg.get("algo"), "shield": train_cfg.get("shield"), "seed": manifest.get("seed")}
    audit = audit_recommendations(recs, meta=meta, kind=kind, sensitive=attrs, policy=policy, scope=scope,
                                  n_boot=n_boot, seed=seed, thresholds=thresholds, intersections=intersections)
    audit["mitigation"] = _mitigation(run_dir, manifest)
    json_out = Path(json_path) if json_path is not None else run_dir / DEFAULT_JSON
    pdf_out = Path(pdf_path) if pdf_path is not None else run_dir / DEFAULT_PDF
    write_json(json_out, audit)
    if write_pdf:
        write_audit_pdf(audit, pdf_out)
    if update_manifest:
        _record_artifacts(run_dir, json_out, pdf_out if write_pdf else None)
    return AuditResult(audit=audit, json_path=json_out, pdf_path=pdf_out if write_pdf else None)


def _mitigation(run_dir: Path, manifest: dict) -> dict | None:
    """The run's fairness re-weighting, as training recorded it in metrics.json (None if unused)."""
    path = run_dir / manifest.get("artifacts", {}).get("metrics", "metrics.json")
    try:
        return json.loads(path.read_text()).get("fairness_reweight")
    except (OSError, ValueError):
        return None


def _record_artifacts(run_dir: Path, json_out: Path, pdf_out: Path | None) -> None:
    """Add audit_json / audit_pdf / reports_dir to the manifest, for files inside the run directory."""
    manifest = read_manifest(run_dir)
    arts = dict(manifest.get("artifacts", {}))
    root = run_dir.resolve()
    changed = False
    for key, path in (("audit_json", json_out), ("audit_pdf", pdf_out)):
        if path is None:
            continue
        p = Path(path).resolve()
        if p.is_relative_to(root):
            rel = p.relative_to(root).as_posix()
            if arts.get(key) != rel:
                arts[key], changed = rel, True
            if key == "audit_pdf" and "reports_dir" not in arts and p.parent != root:
                arts["reports_dir"], changed = p.parent.relative_to(root).as_posix(), True
    if changed:
        manifest["artifacts"] = arts
        write_manifest(run_dir, manifest)
