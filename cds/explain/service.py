"""What ``cds explain`` and ``cds recommend`` do (the CLI only parses arguments).

``explain_stay(run, stay=ID, step=T)``: one patient of the run's cohort, at every step or
at one step; the state at step t is what was charted up to t (carried forward within the
stay, then the training medians), as at training time.

``recommend_file(run, input, out)``: a CSV or Parquet table of states (columns stay_id,
step and the model's feature columns; NaN = not charted in that block), validated like
``cds cohort import``; each stay's rows are carried forward in step order. Every row gets
its recommendation and explanation, in the input's row order: Parquet (.parquet, .pq) or
JSON lines (.jsonl) by the extension of ``out``; without ``out``, JSON lines on stdout.
Bad input raises ``CdsInputError`` before anything is written.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from ..cohort import validate as v
from ..cohort.catalog import BY_NAME
from ..cohort.store import load_cohort
from ..errors import CdsInputError
from ..io import _json_default, atomic_path
from ..runs import read_manifest, resolve_run
from .explanation import Explainer, Explanation

OUT_SUFFIXES = (".parquet", ".pq", ".jsonl")
EXTRA_OK = ("action", "reward", "terminal", "timeout", "behaviour_prob")  # ignored if present
ERR_NO_STAY = "stay {stay} is not in the run's cohort {cohort!r}"
ERR_NO_STEP = "stay {stay} has no step {step}; its steps are {steps}"
ERR_OUT_EXT = "{file}: unsupported output type {ext!r}; expected .parquet, .pq or .jsonl"
ERR_OUT_DIR = "{file}: is a directory; give a file name ending in .parquet, .pq or .jsonl"
ERR_CATEGORY = (
    "{file}: column {col!r} has {example} at {rows}, which the model does not know; expected one of {known}"
)


@dataclass
class StepExplanation:
    stay_id: int
    step: int
    explanation: Explanation

    def to_dict(self) -> dict:
        """The record's nine keys at the top level (scripts rely on them), then stay_id and step."""
        return {**self.explanation.to_dict(), "stay_id": self.stay_id, "step": self.step}

    def text(self) -> str:
        return f"stay {self.stay_id}, step {self.step}\n{self.explanation.text()}"


def _run_and_explainer(run) -> tuple[Path, dict, Explainer]:
    run_dir = resolve_run(run)
    return run_dir, read_manifest(run_dir), Explainer.from_run(run_dir)


def explain_stay(run, *, stay: int, step: int | None = None) -> list[StepExplanation]:
    """Explanations for one stay of the run's cohort: every step, or only ``step``."""
    run_dir, manifest, explainer = _run_and_explainer(run)
    cohort = load_cohort(manifest["cohort"]["path"])
    tl = cohort.timeline
    tl = tl[tl["stay_id"] == stay].sort_values("step", kind="stable").reset_index(drop=True)
    if tl.empty:
        raise CdsInputError(ERR_NO_STAY.format(stay=stay, cohort=cohort.name))
    feat = explainer.featurizer
    attrs = tl[["stay_id"]].merge(cohort.stays, on="stay_id", how="left") if feat.sensitive else None
    clinical = feat.clinical(tl)  # carried forward over the whole stay, so step t sees steps <= t
    steps = tl["step"].to_numpy(np.int64)
    rows = np.arange(len(tl))
    if step is not None:
        rows = np.flatnonzero(steps == step)
        if rows.size == 0:
            raise CdsInputError(ERR_NO_STEP.format(stay=stay, step=step, steps=_steps_text(steps)))
    scaled = feat.scale(clinical[rows], None if attrs is None else attrs.iloc[rows].reset_index(drop=True))
    exps = explainer.explain(clinical[rows], scaled=scaled)
    return [StepExplanation(int(stay), int(steps[r]), e) for r, e in zip(rows, exps)]


def _steps_text(steps: np.ndarray) -> str:
    s = sorted(set(int(x) for x in steps))
    if s == list(range(s[0], s[-1] + 1)):
        return f"{s[0]}..{s[-1]}"
    return ", ".join(map(str, s[:10])) + (" ..." if len(s) > 10 else "")


# ----------------------------------------------------------------------------- batch mode
def read_states(file: str | os.PathLike, featurizer) -> pd.DataFrame:
    """The input table, validated: stay_id, step (whole numbers, no gaps in the columns),
    the features (numeric, within physiological limits, NaN = not charted), the
    sensitive attributes if the model reads them; steps rising within each stay."""
    label = str(file)
    df = v.read_table(file)
    cols = [str(c) for c in df.columns]
    df.columns = cols
    required = ["stay_id", "step", *featurizer.features, *featurizer.sensitive]
    absent = [c for c in required if c not in cols]
    v.check_misspelt(cols, file=label, known={*required, *EXTRA_OK}, absent=absent)
    n = len(featurizer.features)
    expected = f"stay_id, step and the model's {n} features ({', '.join(featurizer.features)})"
    if featurizer.sensitive:
        expected += f" and {', '.join(featurizer.sensitive)}"
    v.check_required(cols, file=label, required=required, expected=expected)
    out = {"stay_id": v.integer(df, "stay_id", file=label), "step": v.integer(df, "step", file=label)}
    for f in featurizer.features:
        s = v.numeric(df, f, file=label)
        if f in BY_NAME:
            v.check_limits(s, col=f, file=label, limits=BY_NAME[f].limits, unit=BY_NAME[f].unit)
        out[f] = s
    for a in featurizer.sensitive:
        v.check_no_missing(df[a], col=a, file=label)
        s = df[a].astype(str)
        known = featurizer.categories[a]
        bad = ~s.isin(known)
        if bad.any():
            raise v.fail(
                ERR_CATEGORY,
                file=label,
                col=a,
                example=v.show(s[bad].iloc[0]),
                rows=v.rows_text(s.index[bad]),
                known=v.names_text(known),
            )
        out[a] = s
    v.check_steps(out["stay_id"], out["step"], file=label, stay_col="stay_id", step_col="step")
    return pd.DataFrame(out)


def _check_out(out: str | os.PathLike | None) -> None:
    if out is None:
        return
    path = Path(out)
    if path.is_dir():
        raise CdsInputError(ERR_OUT_DIR.format(file=out))
    if path.suffix.lower() not in OUT_SUFFIXES:
        raise CdsInputError(ERR_OUT_EXT.format(file=out, ext=path.suffix or path.name))


def recommend_table(run, file: str | os.PathLike) -> tuple[pd.DataFrame, list[Explanation]]:
    """(validated input states, one explanation per row in input order)."""
    _, _, explainer = _run_and_explainer(run)
    feat = explainer.featurizer
    states = read_states(file, feat)
    order = np.argsort(states["stay_id"].to_numpy(), kind="stable")  # steps already rise within a stay
    tl = states.iloc[order].reset_index(drop=True)
    clinical = np.empty((len(states), len(feat.features)))
    clinical[order] = feat.clinical(tl)
    attrs = states[list(feat.sensitive)] if feat.sensitive else None
    scaled = feat.scale(clinical, attrs)
    return states, explainer.explain(clinical, scaled=scaled)


def _records(states: pd.DataFrame, exps: list[Explanation]) -> Iterator[dict]:
    for sid, step, e in zip(states["stay_id"].tolist(), states["step"].tolist(), exps):
        yield {
            "stay_id": sid,
            "step": step,
            "recommended_action": e.action,
            "action_label": e.action_label,
            "explanation": e.to_dict(),
        }


def recommendation_lines(run, file: str | os.PathLike) -> list[str]:
    """JSON lines, one per input row (everything validated and computed first)."""
    states, exps = recommend_table(run, file)
    return [json.dumps(rec, default=_json_default) for rec in _records(states, exps)]


def recommend_file(run, file: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write the recommendations with their explanations to ``out`` (atomic); returns its path."""
    _check_out(out)
    states, exps = recommend_table(run, file)
    out = Path(out)
    with atomic_path(out) as tmp:
        if out.suffix.lower() == ".jsonl":
            with open(tmp, "w", encoding="utf-8") as fh:
                for rec in _records(states, exps):
                    fh.write(json.dumps(rec, default=_json_default) + "\n")
        else:
            flat_table(states, exps).to_parquet(tmp, index=False)
    return out


def flat_table(states: pd.DataFrame, exps: list[Explanation]) -> pd.DataFrame:
    """One row per state: the recommendation, Q-values, the rule, the top features, the
    shield and OOD flags, and the whole explanation as JSON (column ``explanation``)."""
    n_actions = len(exps[0].q_values) if exps else 0
    out: dict[str, object] = {
        "stay_id": states["stay_id"].to_numpy(np.int64),
        "step": states["step"].to_numpy(np.int64),
    }
    out["recommended_action"] = np.array([e.action for e in exps], np.int64)
    out["action_label"] = [e.action_label for e in exps]
    out["greedy_action"] = np.array([e.shield.greedy_action for e in exps], np.int64)
    out["shield_overridden"] = np.array([e.shield.overridden for e in exps], bool)
    out["ood"] = np.array([bool(e.ood.is_ood) if e.ood is not None else False for e in exps], bool)
    q = np.stack([e.q_values for e in exps]) if exps else np.zeros((0, n_actions))
    for j in range(n_actions):
        out[f"q_{j}"] = q[:, j].astype(np.float32)
    out["rule"] = [e.rule.rule.text if e.rule is not None else None for e in exps]
    out["rule_agrees"] = [e.rule.agrees if e.rule is not None else None for e in exps]
    out["top_relevance"] = [", ".join(t["feature"] for t in e.relevance.top()) for e in exps]
    out["top_attention"] = [
        ", ".join(t["feature"] for t in e.attention.top()) if e.attention else None for e in exps
    ]
    out["bias_share"] = np.array(
        [np.nan if e.relevance.bias_share is None else e.relevance.bias_share for e in exps]
    )
    out["latency_ms"] = np.array([e.latency_ms for e in exps])
    out["explanation"] = [json.dumps(e.to_dict(), default=_json_default) for e in exps]
    return pd.DataFrame(out)
