"""The fairness audit of a recommendations table: pure functions, no files.

``audit_frame(recs, sensitive=..., policy_col=..., label_col=..., classes=...)`` returns
a JSON-ready dict with, per policy, attribute (single and intersectional) and action
class:

* demographic parity: selection rate per group, difference (max − min) and ratio
  (min / max) across groups;
* equalized odds: TPR and FPR per group against the label (the oracle's action),
  their differences, and the equalized odds difference (the larger of the two);
* disparate impact: each group's selection rate over the reference group's (the
  group with the most stays), against the four-fifths band 0.8–1.25;
* 95% stay-level bootstrap CIs, a verdict per metric (see :mod:`cds.fairness.verdict`),
  chi-square tests of the selection rates across groups (Rao–Scott corrected for the
  clustering of rows within stays; Holm-adjusted across the audit);
* the model beside the clinicians: does the model amplify, reduce or inherit the
  clinicians' disparity (paired bootstrap of the difference)?

Point estimates come from fairlearn's ``MetricFrame`` with ``selection_rate`` on per-class
binary indicators (fairlearn's own demographic-parity functions would silently read a
multi-class action as "action == 1"). TPR and FPR are selection rates among the rows
the label marks positive and negative. The rows are first collapsed into unique
(group, label, actions) combinations with counts as sample weights, which gives
fairlearn's numbers exactly and much faster.

Length: the counts (row indicators, groups, per-policy totals) are in :mod:`.counts`, the
resampling in :mod:`.bootstrap`, the verdict maths in :mod:`.verdict` and :mod:`.power`, the
strata and pooled estimators in :mod:`.need`. This module (about 1,100 lines) holds the statistics of one
policy, attribute and class, their family-wise judging and the JSON they become: they share
the same small dataclasses (:class:`PolicyStats`, :class:`ClassAudit`, :class:`Judged`).
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from fairlearn.metrics import MetricFrame, selection_rate
from scipy.stats import chi2 as chi2_dist
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.proportion import proportions_chisquare

from ..errors import CdsInputError
from . import need, power
from .bootstrap import percentile_ci, stay_weights
from .classes import ActionClass
from .counts import SEP, Grouping, Layout, PolicyCounts, _grouping, _indicators, attribute_name
from .verdict import EFFECT_TEXT, FAIL, INCONCLUSIVE, PASS, Thresholds, combine, compare_effect, judge

SCHEMA = "cds.audit/1"
POLICY_NAMES = {"recommended_action": "model", "clinician_action": "clinician"}
HEADLINE_METRICS = ("dp_difference", "eo_difference", "disparate_impact")

ERR_EMPTY = "the recommendations table is empty: nothing to audit"
ERR_COLUMN = "the recommendations table has no {what} column {col!r}; columns: {cols}"
ERR_NO_SENSITIVE = "no sensitive attributes to audit: pass at least one"
ERR_NO_POLICY = "no policy to audit: pass at least one policy column"
ERR_NO_CLASSES = "no action classes to audit"
ERR_INTERSECTION = "intersection {value!r} names an attribute that is not audited; audited: {choices}"
ERR_BOOT = "n_boot must be at least 1000 for the audit's 95% CIs, got {n}"

VERDICT_RULE = ("PASS when the finding's excess over the tolerance is below 0 at the family-wise level (Holm-adjusted "
                "one-sided p < alpha) and every group was assessed; FAIL when it is above 0 at that level; INCONCLUSIVE "
                "otherwise, with the minimum detectable difference. Equivalently: PASS when the multiplicity-adjusted "
                "CI lies inside the tolerance, FAIL when it lies outside.")

METRIC_DEFINITIONS = {
    "selection_rate": "P(policy action in class | group): share of the group's rows (4-hour blocks) whose "
                      "action falls in the class.",
    "dp_difference": "Demographic parity difference: max − min of the groups' selection rates (0 = parity).",
    "dp_ratio": "Demographic parity ratio: min / max of the groups' selection rates (1 = parity).",
    "tpr": "True positive rate: P(policy action in class | label action in class, group), the label being "
           "the oracle's action (\"needs treatment\").",
    "fpr": "False positive rate: P(policy action in class | label action not in class, group).",
    "tpr_difference": "max − min of the groups' TPRs.",
    "fpr_difference": "max − min of the groups' FPRs.",
    "eo_difference": "Equalized odds difference: the larger of the TPR and FPR differences (0 = equal odds).",
    "disparate_impact": "Disparate impact: a group's selection rate / the reference group's (the group with "
                        "the most stays); the four-fifths rule asks for 0.8 ≤ DI ≤ 1.25. The summary shows the "
                        "group farthest from 1.",
}


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays as Python values and NaN / inf as None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _nan_to_none(obj.item()) if obj.ndim == 0 else [jsonable(v) for v in obj.tolist()]
    return _nan_to_none(obj)


def _est(value, lo, hi, **extra) -> dict:
    return {"value": _nan_to_none(value), "ci": [_nan_to_none(lo), _nan_to_none(hi)],
            **{k: _nan_to_none(v) for k, v in extra.items()}}


def attribute_sets(sensitive: Sequence[str], intersections: str | Sequence[Sequence[str]] | None = "pairs"
                   ) -> list[tuple[str, ...]]:
    """Single attributes, then intersections (``"pairs"``: every pair; ``None``: none; or a list)."""
    singles = [(a,) for a in sensitive]
    if intersections is None or intersections == "none" or intersections is False:
        inter: list[tuple[str, ...]] = []
    elif intersections == "pairs":
        inter = list(itertools.combinations(sensitive, 2))
    else:
        inter = []
        for combo in intersections:
            combo = tuple(combo)
            bad = [a for a in combo if a not in sensitive]
            if bad or len(combo) < 2:
                raise CdsInputError(ERR_INTERSECTION.format(value=SEP.join(combo), choices=", ".join(sensitive)))
            inter.append(combo)
    return singles + inter


def _policies(policy_col: str | Mapping[str, str]) -> dict[str, str]:
    if isinstance(policy_col, str):
        return {POLICY_NAMES.get(policy_col, policy_col): policy_col}
    return dict(policy_col)


def _as_columns(y) -> np.ndarray:
    """fairlearn hands a one-column matrix over as a vector: make it a matrix again."""
    y = np.asarray(y)
    return y.reshape(-1, 1) if y.ndim == 1 else y


def _columnwise_selection_rate(y_true: np.ndarray, y_pred: np.ndarray, sample_weight: np.ndarray) -> np.ndarray:
    """fairlearn's ``selection_rate`` on each column of a 2-D indicator matrix."""
    y_true, y_pred = _as_columns(y_true), _as_columns(y_pred)
    return np.array([selection_rate(y_true[:, k], y_pred[:, k], sample_weight=sample_weight)
                     for k in range(y_pred.shape[1])], dtype=float)


def _columnwise_conditional_rate(y_true: np.ndarray, y_pred: np.ndarray, sample_weight: np.ndarray, *,
                                 positive: bool) -> np.ndarray:
    """TPR (``positive``) or FPR per column: fairlearn's ``selection_rate`` among the rows whose
    label is positive (negative); NaN where there are none."""
    y_true, y_pred = _as_columns(y_true), _as_columns(y_pred)
    out = np.full(y_pred.shape[1], np.nan)
    for k in range(y_pred.shape[1]):
        m = (y_true[:, k] == 1) if positive else (y_true[:, k] == 0)
        if sample_weight[m].sum() > 0:
            out[k] = selection_rate(y_true[m, k], y_pred[m, k], sample_weight=sample_weight[m])
    return out


def _tpr_columns(y_true, y_pred, sample_weight):
    return _columnwise_conditional_rate(y_true, y_pred, sample_weight, positive=True)


def _fpr_columns(y_true, y_pred, sample_weight):
    return _columnwise_conditional_rate(y_true, y_pred, sample_weight, positive=False)


def _fairlearn_rates(recs: pd.DataFrame, codes: np.ndarray, n_groups: int, pols: Mapping[str, str],
                     label_col: str | None, classes: Sequence[ActionClass]) -> dict[str, np.ndarray | None]:
    """Selection rate, TPR and FPR per (policy, group, class), one fairlearn ``MetricFrame`` per policy.

    The sensitive feature is the row's group code (``codes``, 0 .. n_groups-1; the groups of an
    intersection are the combinations of its attributes' values). A policy's rows (its action >= 0)
    are collapsed into unique (group, label, action) combinations, counted as sample weights;
    ``y_pred`` is the 2-D matrix of per-class indicators and ``y_true`` the label's.
    """
    P, G, C = len(pols), n_groups, len(classes)
    names = ["selection_rate", "tpr", "fpr"] if label_col else ["selection_rate"]
    out: dict[str, np.ndarray | None] = {"selection_rate": None, "tpr": None, "fpr": None}
    for m in names:
        out[m] = np.full((P, G, C), np.nan)
    lab = recs[label_col].to_numpy() if label_col else None
    for i, pcol in enumerate(pols.values()):
        act = recs[pcol].to_numpy()
        mine = act >= 0
        frame = pd.DataFrame({"_g": codes[mine], "_a": act[mine], **({"_l": lab[mine]} if lab is not None else {})})
        comp = frame.groupby(list(frame.columns), sort=False).size().reset_index(name="_w")
        y_pred = np.stack([np.isin(comp["_a"].to_numpy(), c.actions) for c in classes], axis=1).astype(int)
        if lab is not None:
            y_true = np.stack([np.isin(comp["_l"].to_numpy(), c.actions) for c in classes], axis=1).astype(int)
            metrics = {"selection_rate": _columnwise_selection_rate, "tpr": _tpr_columns, "fpr": _fpr_columns}
        else:
            y_true = np.zeros_like(y_pred)
            metrics = {"selection_rate": _columnwise_selection_rate}
        w = comp["_w"].to_numpy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mf = MetricFrame(metrics=metrics, y_true=y_true, y_pred=y_pred, sensitive_features=comp["_g"].to_numpy(),
                             sample_params={m: {"sample_weight": w} for m in metrics})
        for m in metrics:
            for key, val in mf.by_group[m].items():
                gi = int(key[0] if isinstance(key, tuple) else key)
                if isinstance(val, np.ndarray):
                    out[m][i, gi, :] = val.reshape(C)
    return out


def _masked_max(x: np.ndarray, mask: np.ndarray, axis: int = 0) -> np.ndarray:
    """NaN-aware max over the groups in ``mask`` (groups on ``axis``); NaN where none is defined."""
    shape = [1] * x.ndim
    shape[axis] = mask.shape[0]
    xm = np.where(mask.reshape(shape), x, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmax(xm, axis=axis)


def _range_stats(pt: np.ndarray, bt: np.ndarray, mask: np.ndarray):
    """Difference (max − min) and ratio (min / max) across the assessed groups, per class.

    ``pt`` (G, C) point values, ``bt`` (B, G, C) resampled values, ``mask`` (G, C) assessed
    groups. Returns ``diff_pt (C,), diff_bt (B, C), ratio_pt (C,), ratio_bt (B, C)``; NaN for
    a class with fewer than two assessed groups.
    """
    enough = mask.sum(axis=0) >= 2
    p = np.where(mask, pt, np.nan)
    b = np.where(mask[None], bt, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        pmax, pmin = np.nanmax(p, axis=0), np.nanmin(p, axis=0)
        bmax, bmin = np.nanmax(b, axis=1), np.nanmin(b, axis=1)
        d_pt, d_bt = pmax - pmin, bmax - bmin
        r_pt, r_bt = np.where(pmax > 0, pmin / pmax, np.nan), np.where(bmax > 0, bmin / bmax, np.nan)
    nan = np.nan
    return (np.where(enough, d_pt, nan), np.where(enough[None], d_bt, nan), np.where(enough, r_pt, nan),
            np.where(enough[None], r_bt, nan))


def _all_groups_spread(pt: np.ndarray) -> tuple[float, float]:
    """fairlearn's MetricFrame.difference() / .ratio(): over every group with a value."""
    f = pt[np.isfinite(pt)]
    if f.size == 0:
        return np.nan, np.nan
    return float(f.max() - f.min()), float(f.min() / f.max()) if f.max() > 0 else np.nan


def _chi2_test(sel: np.ndarray, n: np.ndarray, boot_rates: np.ndarray, mask: np.ndarray) -> dict:
    """Chi-square test of equal selection rates across the masked groups, Rao–Scott corrected."""
    if mask.sum() < 2:
        return {"test": "chi-square (Rao–Scott)", "groups": int(mask.sum()), "statistic": None, "df": None,
                "p_value_rows": None, "design_effect": None, "p_value": None, "note": "fewer than two assessed groups"}
    count, nobs = np.round(sel[mask]).astype(np.int64), np.round(n[mask]).astype(np.int64)
    df = int(mask.sum() - 1)
    if count.sum() == 0 or count.sum() == nobs.sum():
        return {"test": "chi-square (Rao–Scott)", "groups": int(mask.sum()), "statistic": 0.0, "df": df,
                "p_value_rows": 1.0, "design_effect": None, "p_value": 1.0, "note": "no variation in selection"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stat, p_rows, _ = proportions_chisquare(count, nobs)
    rate = count / nobs
    var_srs = rate * (1 - rate) / nobs
    with np.errstate(all="ignore"):
        var_boot = np.nanvar(boot_rates[:, mask], axis=0, ddof=1)
        deff = var_boot / var_srs
    ok = np.isfinite(deff) & (var_srs > 0)
    d = max(1.0, float(np.mean(deff[ok]))) if ok.any() else 1.0
    stat_rs = float(stat) / d
    return {"test": "chi-square (Rao–Scott)", "groups": int(mask.sum()), "statistic": stat_rs, "df": df,
            "p_value_rows": float(p_rows), "design_effect": d, "p_value": float(chi2_dist.sf(stat_rs, df))}


def _check_input(recs: pd.DataFrame, *, sensitive: list[str], pols: dict[str, str], classes, n_boot: int,
                 stay_col: str, label_col: str | None, strata_col: str | None) -> None:
    if len(recs) == 0:
        raise CdsInputError(ERR_EMPTY)
    if not sensitive:
        raise CdsInputError(ERR_NO_SENSITIVE)
    if not pols:
        raise CdsInputError(ERR_NO_POLICY)
    if not classes:
        raise CdsInputError(ERR_NO_CLASSES)
    if n_boot < 1000:
        raise CdsInputError(ERR_BOOT.format(n=n_boot))
    cols_txt = ", ".join(map(str, recs.columns))
    for what, cols in (("stay", [stay_col]), ("sensitive", sensitive), ("policy", list(pols.values())),
                       ("label", [label_col] if label_col else []), ("strata", [strata_col] if strata_col else [])):
        for c in cols:
            if c not in recs.columns:
                raise CdsInputError(ERR_COLUMN.format(what=what, col=c, cols=cols_txt))


@dataclass(frozen=True)
class Disparity:
    """A policy's disparity for one (attribute, class, metric): larger is worse. The point value
    and its resampled values, for the paired model-versus-clinicians comparison."""

    point: float
    boot: np.ndarray


@dataclass(frozen=True)
class Judged:
    """What the family-wise verdict of one finding needs: its excess over the tolerance, the
    JSON entry to write the verdict into, the groups left unassessed, and the MDD's inputs."""

    excess: Disparity
    entry: dict
    unassessed: str  # "" when every group was assessed
    testable: bool  # at least two assessed groups to compare
    mdd: Callable[[float], tuple[float | None, str]]  # alpha -> (MDD, its sentence)


@dataclass(frozen=True)
class ClassAudit:
    """The audit of one (policy, attribute, class): its JSON result, its disparities and findings."""

    result: dict
    disparities: dict[str, Disparity]
    test: dict
    judged: dict[str, Judged]


@dataclass(frozen=True)
class PolicyStats:
    """The vectorised statistics of one policy and attribute, every class at once."""

    sr_pt: np.ndarray
    sr_ci: tuple
    d: tuple  # demographic parity: diff_pt, diff_bt, ratio_pt, ratio_bt, diff_ci, ratio_ci
    di_pt: np.ndarray
    di_bt: np.ndarray
    di_ci: tuple
    ref_pt: np.ndarray
    dev_pt: np.ndarray
    dev_bt: np.ndarray
    sr_bt: np.ndarray
    eo: dict | None  # tpr_pt, fpr_pt, tpr_ci, fpr_ci, t, f, e (each pt, bt, ci)


def _policy_stats(k: PolicyCounts, fl: dict, g: Grouping, ci_level: float, has_label: bool) -> PolicyStats:
    C = k.sel_pt.shape[1]
    with np.errstate(all="ignore"):
        sr_bt = k.sel_bt / k.n_bt[:, :, None]
        if has_label:
            tpr_bt, fpr_bt = k.tp_bt / k.pos_bt, (k.sel_bt - k.tp_bt) / k.neg_bt
        _check_same(fl["selection_rate"], k.sel_pt / k.n_pt[:, None], "selection rate")
        if has_label:
            _check_same(fl["tpr"], k.tp_pt / k.pos_pt, "TPR")
            _check_same(fl["fpr"], (k.sel_pt - k.tp_pt) / k.neg_pt, "FPR")
    sr_pt = fl["selection_rate"]
    large_gc = np.broadcast_to(g.large[:, None], (g.n, C))
    d_pt, d_bt, r_pt, r_bt = _range_stats(sr_pt, sr_bt, large_gc)
    ref = g.ref
    dev_mask = g.large & g.large[ref] & (np.arange(g.n) != ref)  # groups whose DI enters the comparison
    with np.errstate(all="ignore"):
        ref_pt, ref_bt = sr_pt[ref], sr_bt[:, ref, :]
        di_pt = np.where(ref_pt > 0, sr_pt / ref_pt, np.nan)
        di_bt = np.where(ref_bt[:, None, :] > 0, sr_bt / ref_bt[:, None, :], np.nan)
        dev_pt = _masked_max(np.abs(np.log(di_pt)), dev_mask)
        dev_bt = _masked_max(np.abs(np.log(di_bt)), dev_mask, axis=1)
    eo = None
    if has_label:
        tpr_ok, fpr_ok = k.pos_stays >= g.min_stays, k.neg_stays >= g.min_stays
        t_pt, t_bt, _, _ = _range_stats(fl["tpr"], tpr_bt, tpr_ok)
        f_pt, f_bt, _, _ = _range_stats(fl["fpr"], fpr_bt, fpr_ok)
        e_pt, e_bt = np.maximum(t_pt, f_pt), np.maximum(t_bt, f_bt)
        eo = {"tpr_pt": fl["tpr"], "fpr_pt": fl["fpr"], "tpr_bt": tpr_bt, "fpr_bt": fpr_bt, "tpr_ci": percentile_ci(tpr_bt, ci_level),
              "fpr_ci": percentile_ci(fpr_bt, ci_level), "tpr_ok": tpr_ok, "fpr_ok": fpr_ok,
              "t": (t_pt, t_bt, percentile_ci(t_bt, ci_level)), "f": (f_pt, f_bt, percentile_ci(f_bt, ci_level)),
              "e": (e_pt, e_bt, percentile_ci(e_bt, ci_level))}
    return PolicyStats(sr_pt, percentile_ci(sr_bt, ci_level),
                       (d_pt, d_bt, r_pt, r_bt, percentile_ci(d_bt, ci_level), percentile_ci(r_bt, ci_level)),
                       di_pt, di_bt, percentile_ci(di_bt, ci_level), ref_pt, dev_pt, dev_bt, sr_bt, eo)


def _audit_class(j: int, st: PolicyStats, k: PolicyCounts, g: Grouping, *, thresholds: Thresholds,
                 eo_reason: str | None) -> ClassAudit:
    """The JSON result of class ``j`` of one policy and attribute, and its disparities."""
    labels, min_stays = g.labels, g.min_stays
    d_pt, d_bt, r_pt, _, d_ci, r_ci = st.d
    v, why = judge(d_ci[0][j], d_ci[1][j], band=thresholds.band("dp_difference"), group_stays=g.sizes,
                   min_stays=min_stays)
    d_all, r_all = _all_groups_spread(st.sr_pt[:, j])
    dp = {"difference": _est(d_pt[j], d_ci[0][j], d_ci[1][j], value_all_groups=d_all, verdict=v, reason=why),
          "ratio": _est(r_pt[j], r_ci[0][j], r_ci[1][j], value_all_groups=r_all),
          "groups_assessed": [labels[x] for x in range(g.n) if g.large[x]]}
    disp = {"dp_difference": Disparity(d_pt[j], d_bt[:, j])}
    di = _disparate_impact(st.di_pt[:, j], (st.di_ci[0][:, j], st.di_ci[1][:, j]), st.ref_pt[j], g.ref, labels,
                           g.stays, thresholds)
    disp["disparate_impact"] = Disparity(st.dev_pt[j], st.dev_bt[:, j])
    if st.eo is not None:
        eo, disp["eo_difference"] = _equalized_odds(j, st.eo, k, g, thresholds)
    else:
        eo = {"available": False, "reason": eo_reason}
    per_group = {}
    for x in range(g.n):
        entry = {"selection_rate": _est(st.sr_pt[x, j], st.sr_ci[0][x, j], st.sr_ci[1][x, j],
                                        selected_rows=round(k.sel_pt[x, j]))}
        if st.eo is not None:
            e = st.eo
            entry["tpr"] = _est(e["tpr_pt"][x, j], e["tpr_ci"][0][x, j], e["tpr_ci"][1][x, j],
                                positive_rows=round(k.pos_pt[x, j]), positive_stays=k.pos_stays[x, j])
            entry["fpr"] = _est(e["fpr_pt"][x, j], e["fpr_ci"][0][x, j], e["fpr_ci"][1][x, j],
                                negative_rows=round(k.neg_pt[x, j]), negative_stays=k.neg_stays[x, j])
        per_group[labels[x]] = entry
    test = _chi2_test(k.sel_pt[:, j], k.n_pt, st.sr_bt[:, :, j], g.large)
    result = {"groups": per_group, "demographic_parity": dp, "equalized_odds": eo, "disparate_impact": di,
              "test": test}
    judged = {"dp_difference": _judged_dp(j, st, k, g, dp["difference"], thresholds),
              **_judged_di(j, st, k, g, di, thresholds)}
    if st.eo is not None:
        judged["eo_difference"] = _judged_eo(j, st, k, g, eo["difference"], thresholds)
    return ClassAudit(result, disp, test, judged)


def _unassessed(labels: list[str], sizes: np.ndarray, min_stays: int, unit: str = "stays") -> str:
    return ", ".join(f"{labels[x]} ({int(sizes[x])} {unit})" for x in range(len(labels)) if sizes[x] < min_stays)


def _two_smallest(ok: np.ndarray, sizes: np.ndarray) -> list[int]:
    idx = [x for x in np.argsort(sizes, kind="stable") if ok[x]]
    return idx[:2]


def _rate_mdd(tolerance: float, pick: list[int], rate: np.ndarray, rows: np.ndarray, boot: np.ndarray,
              labels: list[str], what: str):
    """The MDD of a max − min of rates, for the two smallest assessed groups ``pick``."""
    def mdd(alpha: float) -> tuple[float | None, str]:
        if len(pick) < 2:
            return None, ""
        a, b = pick
        n1, n2 = (power.effective_size(rate[x], rows[x], boot[:, x]) for x in (a, b))
        v = power.mdd_difference(tolerance=tolerance, n1=n1, n2=n2, p1=rate[a], p2=rate[b], alpha=alpha)
        if v is None:
            return None, ""
        return v, (f"a {what} up to {v:.2f} could go undetected ({power.POWER:.0%} power; smallest groups "
                   f"{labels[a]}, {labels[b]})")
    return mdd


def _judged_dp(j: int, st: PolicyStats, k: PolicyCounts, g: Grouping, entry: dict, th: Thresholds) -> Judged:
    tol = th.band("dp_difference")[1]
    d_pt, d_bt = st.d[0][j], st.d[1][:, j]
    pick = _two_smallest(g.large, g.stays)
    return Judged(Disparity(d_pt - tol, d_bt - tol), entry, _unassessed(g.labels, g.stays, g.min_stays),
                  int(g.large.sum()) >= 2, _rate_mdd(tol, pick, st.sr_pt[:, j], k.n_pt, st.sr_bt[:, :, j], g.labels, "DP difference"))


def _judged_eo(j: int, st: PolicyStats, k: PolicyCounts, g: Grouping, entry: dict, th: Thresholds) -> Judged:
    tol = th.band("eo_difference")[1]
    e = st.eo
    e_pt, e_bt = e["e"][0][j], e["e"][1][:, j]
    tpr = _rate_mdd(tol, _two_smallest(e["tpr_ok"][:, j], k.pos_stays[:, j]), e["tpr_pt"][:, j], k.pos_pt[:, j],
                    e["tpr_bt"][:, :, j], g.labels, "TPR difference")
    fpr = _rate_mdd(tol, _two_smallest(e["fpr_ok"][:, j], k.neg_stays[:, j]), e["fpr_pt"][:, j], k.neg_pt[:, j],
                    e["fpr_bt"][:, :, j], g.labels, "FPR difference")

    def mdd(alpha: float) -> tuple[float | None, str]:
        got = [x for x in (tpr(alpha), fpr(alpha)) if x[0] is not None]
        return max(got, key=lambda x: x[0]) if got else (None, "")

    small = "; ".join(x for x in (_unassessed(g.labels, k.pos_stays[:, j], g.min_stays, "stays with label positive"),
                                  _unassessed(g.labels, k.neg_stays[:, j], g.min_stays, "stays with label negative"))
                      if x)
    testable = int(e["tpr_ok"][:, j].sum()) >= 2 or int(e["fpr_ok"][:, j].sum()) >= 2
    return Judged(Disparity(e_pt - tol, e_bt - tol), entry, small, testable, mdd)


def _out_of_band(di, band: tuple[float, float]):
    """``max(log lo − log DI, log DI − log hi)``: > 0 exactly when DI lies outside the band."""
    lo, hi = band
    with np.errstate(all="ignore"):
        return np.maximum(math.log(lo) - np.log(di), np.log(di) - math.log(hi))


def _di_mdd(x: int, ref: int, rate: np.ndarray, rows: np.ndarray, boot: np.ndarray, labels: list[str], low: float):
    def mdd(alpha: float) -> tuple[float | None, str]:
        n_g = power.effective_size(rate[x], rows[x], boot[:, x])
        n_r = power.effective_size(rate[ref], rows[ref], boot[:, ref])
        v = power.mdd_ratio(low=low, n_group=n_g, n_ref=n_r, p_ref=rate[ref], alpha=alpha)
        if v is None:
            return None, ""
        return v, (f"a disparate impact as low as {v:.2f} could go undetected ({power.POWER:.0%} power; "
                   f"{labels[x]} against {labels[ref]})")
    return mdd


def _judged_di(j: int, st: PolicyStats, k: PolicyCounts, g: Grouping, entry: dict, th: Thresholds
               ) -> dict[str, Judged]:
    """One finding per group against the reference group (both assessed): its ratio's excess over the band."""
    band = th.band("disparate_impact")
    ref = g.ref
    out = {}
    for x in range(g.n):
        if x == ref or not (g.large[x] and g.large[ref]):
            continue
        e = entry["by_group"][g.labels[x]]
        ok = bool(st.ref_pt[j] > 0)
        out[f"disparate_impact:{g.labels[x]}"] = Judged(
            Disparity(float(_out_of_band(st.di_pt[x, j], band)) if ok else np.nan,
                      _out_of_band(st.di_bt[:, x, j], band)), e, "", ok,
            _di_mdd(x, ref, st.sr_pt[:, j], k.n_pt, st.sr_bt[:, :, j], g.labels, band[0]))
    return out


def _recombine_di(entry: dict, unassessed: str) -> None:
    """The DI verdict of an attribute and class from its groups' family-wise verdicts (in place)."""
    by = entry["by_group"]
    judged = {gname: e for gname, e in by.items() if e.get("test")}
    fails = [gname for gname, e in judged.items() if e["verdict"] == FAIL]
    ref = entry["reference"]
    if fails:
        entry["verdict"] = FAIL
        entry["reason"] = f"outside the band against {ref} at the family-wise level: {', '.join(fails)}"
        worst = max(fails, key=lambda gname: abs(math.log(by[gname]["value"])) if by[gname]["value"] else 0.0)
        entry["worst_group"], entry["value"], entry["ci"] = worst, by[worst]["value"], by[worst]["ci"]
    elif judged and all(e["verdict"] == PASS for e in judged.values()) and not unassessed:
        entry["verdict"], entry["reason"] = PASS, f"every group inside the band against {ref} at the family-wise level"
    elif judged and all(e["verdict"] == PASS for e in judged.values()):
        entry["verdict"], entry["reason"] = INCONCLUSIVE, (f"inside the band for the assessed groups; not assessed: "
                                                           f"{unassessed}")
    else:
        entry["verdict"] = INCONCLUSIVE
        undecided = [e for e in judged.values() if e["verdict"] == INCONCLUSIVE and e.get("mdd") is not None]
        if undecided:
            w = min(undecided, key=lambda e: e["mdd"])
            entry["reason"] = w["reason"]
            entry["mdd"] = w["mdd"]
        elif not judged:
            entry["reason"] = entry.get("reason") or "no assessed group to compare with the reference group"
        else:
            entry["reason"] = "no verdict at the family-wise level"


def _judge_family(audits: dict[str, dict[str, dict[str, ClassAudit]]], *, alpha: float) -> None:
    """The verdict of every finding of each policy, with Holm's correction over the policy's family
    (every attribute, intersection, class and metric; see :mod:`cds.fairness.power`). In place."""
    for by_attr in audits.values():
        items = [jd for by_c in by_attr.values() for ca in by_c.values() for jd in ca.judged.values()]
        tests = [(jd, power.excess_tests(jd.excess.point, jd.excess.boot)) for jd in items]
        # a finding with fewer than two assessed groups keeps its reason and is not tested
        tested = [(jd, t) for jd, t in tests if t[2] is not None and jd.testable]
        tested_ids = {id(jd) for jd, _ in tested}
        m = len(tested)
        fail, p_fail = power.holm([t[2] for _, t in tested], alpha=alpha)
        ok, p_pass = power.holm([t[3] for _, t in tested], alpha=alpha)
        level = alpha / m if m else alpha
        for (jd, (est, se, pf, pp)), f, pfa, o, ppa in zip(tested, fail, p_fail, ok, p_pass):
            e = jd.entry
            mdd, mdd_txt = jd.mdd(level) if not (f or o) else (None, "")  # only a finding without a verdict needs it
            e["verdict_95ci"] = e["verdict"]
            e["test"] = {"excess": _nan_to_none(est), "se": se, "p_fail": pf, "p_fail_adjusted": pfa,
                         "p_pass": pp, "p_pass_adjusted": ppa, "method": power.METHOD, "alpha": alpha,
                         "family_size": m}
            e["mdd"] = mdd
            e["mdd_alpha"] = level
            if f:
                e["verdict"], e["reason"] = FAIL, f"above the tolerance (Holm-adjusted p {_p_txt(pfa)})"
            elif o and not jd.unassessed:
                e["verdict"], e["reason"] = PASS, f"inside the tolerance (Holm-adjusted p {_p_txt(ppa)})"
            elif o:
                e["verdict"], e["reason"] = INCONCLUSIVE, (f"inside the tolerance for the assessed groups; "
                                                           f"not assessed: {jd.unassessed}")
            else:
                e["verdict"] = INCONCLUSIVE
                e["reason"] = "no verdict at the family-wise level" + (f": {mdd_txt}" if mdd_txt else "")
        for jd, _ in tests:
            if id(jd) not in tested_ids:
                jd.entry.setdefault("verdict_95ci", jd.entry["verdict"])
                jd.entry["verdict"] = INCONCLUSIVE
                jd.entry["test"], jd.entry["mdd"] = None, None


def _family_size(by_attr: dict[str, dict[str, ClassAudit]]) -> int:
    return sum(1 for by_c in by_attr.values() for ca in by_c.values() for jd in ca.judged.values()
               if jd.entry.get("test"))


def _p_txt(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"= {p:.3f}"


def _equalized_odds(j: int, e: dict, k: PolicyCounts, g: Grouping, thresholds: Thresholds) -> tuple[dict, Disparity]:
    band, labels, min_stays = thresholds.band("eo_difference"), g.labels, g.min_stays
    (t_pt, _, t_ci), (f_pt, _, f_ci), (e_pt, e_bt, e_ci) = e["t"], e["f"], e["e"]
    tv, twhy = judge(t_ci[0][j], t_ci[1][j], band=band, min_stays=min_stays,
                     group_stays=dict(zip(labels, k.pos_stays[:, j].tolist())), unit="stays with label positive")
    fv, fwhy = judge(f_ci[0][j], f_ci[1][j], band=band, min_stays=min_stays,
                     group_stays=dict(zip(labels, k.neg_stays[:, j].tolist())), unit="stays with label negative")
    eo = {"available": True,
          "tpr_difference": _est(t_pt[j], t_ci[0][j], t_ci[1][j], verdict=tv, reason=twhy,
                                 value_all_groups=_all_groups_spread(e["tpr_pt"][:, j])[0]),
          "fpr_difference": _est(f_pt[j], f_ci[0][j], f_ci[1][j], verdict=fv, reason=fwhy,
                                 value_all_groups=_all_groups_spread(e["fpr_pt"][:, j])[0]),
          "difference": _est(e_pt[j], e_ci[0][j], e_ci[1][j], verdict=combine([tv, fv]),
                             reason=f"TPR: {twhy}; FPR: {fwhy}"),
          "groups_assessed_tpr": [labels[x] for x in range(g.n) if e["tpr_ok"][x, j]],
          "groups_assessed_fpr": [labels[x] for x in range(g.n) if e["fpr_ok"][x, j]]}
    return eo, Disparity(e_pt[j], e_bt[:, j])


def _audit_policy(g: Grouping, layout: Layout, i: int, fl: dict, classes: Sequence[ActionClass], *,
                  thresholds: Thresholds, ci_level: float, has_label: bool, eo_reason: str | None
                  ) -> dict[str, ClassAudit]:
    """Policy ``i`` on one attribute: every class."""
    k = PolicyCounts.of(g, layout, i)
    st = _policy_stats(k, fl, g, ci_level, has_label)
    return {c.name: _audit_class(j, st, k, g, thresholds=thresholds, eo_reason=eo_reason)
            for j, c in enumerate(classes)}


def _add_need_adjusted(by_class: dict[str, ClassAudit], g: Grouping, gs: Grouping, layout: Layout, i: int,
                       classes: Sequence[ActionClass], *, thresholds: Thresholds, ci_level: float,
                       note: str | None) -> None:
    """Policy ``i``'s need-adjusted DP and DI for every headline class of one attribute (in place):
    from the grouping ``gs`` of the attribute × need stratum."""
    k = PolicyCounts.of(gs, layout, i)
    strata = sorted({v[-1] for v in gs.values})
    G, S, C, B = g.n, len(strata), len(classes), k.sel_bt.shape[0]
    gi = {v: x for x, v in enumerate(g.values)}
    si = {v: x for x, v in enumerate(strata)}
    n_pt, n_bt = np.zeros((G, S)), np.zeros((B, G, S))
    sel_pt, sel_bt = np.zeros((G, S, C)), np.zeros((B, G, S, C))
    stays = np.zeros((G, S), np.int64)
    for x, v in enumerate(gs.values):
        a, b = gi[tuple(v[:-1])], si[v[-1]]
        n_pt[a, b], n_bt[:, a, b], sel_pt[a, b], sel_bt[:, a, b] = k.n_pt[x], k.n_bt[:, x], k.sel_pt[x], k.sel_bt[:, x]
        stays[a, b] = gs.stays[x]
    with np.errstate(all="ignore"):
        sr_pt, sr_bt = sel_pt / n_pt[:, :, None], sel_bt / n_bt[:, :, :, None]
    ok = stays >= g.min_stays
    pools: dict[str, list[int]] = {}
    for b, name in enumerate(strata):
        pools.setdefault(need.pool_of(name), []).append(b)
    band = thresholds.band("disparate_impact")
    w = need.within_strata(sr_pt, sr_bt, ok, g.ref, band)
    tol = thresholds.band("dp_difference")[1]
    dp_ci, di_ci = percentile_ci(w["dp_bt"], ci_level, axis=1), percentile_ci(w["di_bt"], ci_level, axis=1)
    for j, c in enumerate(classes):  # the headline classes only: the strata multiply the family
        ca = by_class[c.name]
        by_stratum = {}
        for b in range(S):
            unassessed = ", ".join(f"{g.labels[a]} ({stays[a, b]} stays)" for a in range(G) if not ok[a, b])
            dg = int(w["di_group"][b, j])
            lo_g, hi_g = int(w["dp_low"][b, j]), int(w["dp_high"][b, j])
            dp = _est(w["dp_pt"][b, j], dp_ci[0][b, j], dp_ci[1][b, j], verdict=INCONCLUSIVE,
                      reason="fewer than two assessed groups in the stratum",
                      groups_assessed=[g.labels[a] for a in range(G) if ok[a, b]],
                      lowest_group=g.labels[lo_g] if lo_g >= 0 else None,
                      highest_group=g.labels[hi_g] if hi_g >= 0 else None)
            by_group = {}
            for a in np.flatnonzero(w["cell"][:, b]):
                r_ci = percentile_ci(w["r_bt"][:, a, b, j], ci_level)
                e = by_group[g.labels[a]] = _est(w["r_pt"][a, b, j], r_ci[0], r_ci[1], verdict=INCONCLUSIVE,
                                                 reason="")
                ca.judged[f"di_adjusted:{strata[b]}:{g.labels[a]}"] = Judged(
                    Disparity(float(_out_of_band(w["r_pt"][a, b, j], band)), _out_of_band(w["r_bt"][:, a, b, j], band)),
                    e, "", bool(np.isfinite(w["r_pt"][a, b, j])), lambda alpha: (None, ""))
            di = _est(w["di_pt"][b, j], di_ci[0][b, j], di_ci[1][b, j], verdict=INCONCLUSIVE,
                      group=g.labels[dg] if dg >= 0 else None, reference=g.labels[g.ref], by_group=by_group,
                      reason="no assessed group to compare with the reference group in the stratum")
            by_stratum[strata[b]] = {"dp_difference": dp, "disparate_impact": di, "not_assessed": unassessed}
            ca.judged[f"dp_adjusted:{strata[b]}"] = Judged(
                Disparity(w["dp_pt"][b, j] - tol, w["dp_bt"][b, :, j] - tol), dp, unassessed,
                int(ok[:, b].sum()) >= 2, lambda alpha: (None, ""))
        pooled = {pool: _pooled(ca, j, idx, g, stays, (sel_pt, n_pt, sel_bt, n_bt), thresholds=thresholds,
                                ci_level=ci_level, pool=pool, strata=[strata[b] for b in idx])
                  for pool, idx in pools.items()}
        ca.result["need_adjusted"] = {"note": note, "strata": strata, "by_stratum": by_stratum, "pooled": pooled}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ca.disparities["dp_adjusted"] = Disparity(np.nanmax(w["dp_pt"][:, j]), np.nanmax(w["dp_bt"][:, :, j], 0))
            ca.disparities["di_adjusted"] = Disparity(np.nanmax(w["di_dev_pt"][:, j]),
                                                      np.nanmax(w["di_dev_bt"][:, :, j], 0))


def _no_mdd(alpha: float) -> tuple[float | None, str]:
    return None, ""


def _pooled(ca: ClassAudit, j: int, idx: list[int], g: Grouping, stays: np.ndarray, counts: tuple, *,
            thresholds: Thresholds, ci_level: float, pool: str, strata: list[str]) -> dict:
    """The Mantel–Haenszel risk ratio and risk difference of each group against the reference group,
    pooled over the strata ``idx`` of one pool, for class ``j``; their findings join ``ca.judged``.

    ``counts``: selected rows and rows per (group, stratum), on the data and per resample. A group
    is assessed when it and the reference group each hold a cell of the pool with at least
    ``min_group_stays`` stays (a lower bound on their stays in the pool)."""
    sel_pt, n_pt, sel_bt, n_bt = counts
    ref, band, tol = g.ref, thresholds.band("disparate_impact"), thresholds.band("dp_difference")[1]
    rr_by, rd_by, small = {}, {}, []
    ref_ok = bool(g.large[ref]) and stays[ref, idx].max() >= g.min_stays
    for x in range(g.n):
        if x == ref:
            continue
        if not (ref_ok and g.large[x] and stays[x, idx].max() >= g.min_stays):
            small.append(f"{g.labels[x]} ({int(stays[x, idx].max())} stays in its largest cell)")
            continue
        pt = (sel_pt[x][idx, j], n_pt[x, idx], sel_pt[ref][idx, j], n_pt[ref, idx])
        bt = (sel_bt[:, x][:, idx, j], n_bt[:, x][:, idx], sel_bt[:, ref][:, idx, j], n_bt[:, ref][:, idx])
        rr_pt, rr_bt = float(need.mh_risk_ratio(*pt)), need.mh_risk_ratio(*bt)
        rd_pt, rd_bt = float(need.mh_risk_difference(*pt)), need.mh_risk_difference(*bt)
        label = g.labels[x]
        for kind, v_pt, v_bt, by in (("rr", rr_pt, rr_bt, rr_by), ("rd", rd_pt, rd_bt, rd_by)):
            lo, hi = percentile_ci(v_bt, ci_level)
            direction = None if not math.isfinite(v_pt) else (
                "lower" if (v_pt < 1 if kind == "rr" else v_pt < 0) else "higher")
            e = by[label] = _est(v_pt, lo, hi, verdict=INCONCLUSIVE, reason="", direction=direction)
            if kind == "rr":
                ex = Disparity(float(_out_of_band(v_pt, band)), _out_of_band(v_bt, band))
            else:
                ex = Disparity(abs(v_pt) - tol, np.abs(v_bt) - tol)
            ca.judged[f"{kind}_pooled:{pool}:{label}"] = Judged(ex, e, "", math.isfinite(v_pt), _no_mdd)
    return {"strata": strata, "reference": g.labels[ref], "not_assessed": small,
            "risk_ratio": {"estimator": "Mantel–Haenszel risk ratio", "band": list(band), "by_group": rr_by},
            "risk_difference": {"estimator": "Mantel–Haenszel risk difference (group − reference)",
                                "band": [-tol, tol], "by_group": rd_by}}


def _pooled_verdict(pooled: dict, key: str) -> dict:
    """The need-adjusted verdict of one (policy, attribute, class) from its pooled comparisons:
    FAIL if one FAILs, PASS if every one PASSes and every group was assessed, else INCONCLUSIVE."""
    items = [(pool, grp, e) for pool, p in pooled.items() for grp, e in p[key]["by_group"].items()]
    small = [f"{s} in {pool}" for pool, p in pooled.items() for s in p["not_assessed"]]
    ref = next((p["reference"] for p in pooled.values()), None)

    def dev(item) -> float:
        v = item[2]["value"]
        if v is None or (key == "risk_ratio" and v <= 0):
            return -1.0
        return abs(math.log(v)) if key == "risk_ratio" else abs(v)

    fails = [it for it in items if it[2]["verdict"] == FAIL]
    if fails:
        verdict = FAIL
        reason = (f"outside the tolerance against {ref} at the family-wise level: "
                  + "; ".join(f"{grp} ({pool}, {e['direction']})" for pool, grp, e in fails))
    elif items and all(e["verdict"] == PASS for _, _, e in items) and not small:
        verdict, reason = PASS, f"every group inside the tolerance against {ref}, in every pool"
    elif items and all(e["verdict"] == PASS for _, _, e in items):
        verdict, reason = INCONCLUSIVE, f"inside the tolerance for the assessed groups; not assessed: {'; '.join(small)}"
    else:
        verdict = INCONCLUSIVE
        reason = "no verdict at the family-wise level" if items else "no assessed group to compare with the reference"
    pick = max(fails or items, key=dev) if (fails or items) else None
    e = pick[2] if pick else {"value": None, "ci": [None, None], "direction": None}
    return {"value": e["value"], "ci": e["ci"], "pool": pick[0] if pick else None, "group": pick[1] if pick else None,
            "reference": ref, "direction": e.get("direction"), "estimator": key, "verdict": verdict,
            "reason": reason}


def _combine_strata(results: dict) -> None:
    """The need-adjusted verdicts of every (policy, attribute, class), in place: each stratum's DI from
    its groups, the strata combined (``within_strata``, detail), and the pooled comparisons combined
    (``dp_difference``, ``disparate_impact``: the need-adjusted verdict)."""
    for by_attr in results.values():
        for by_c in by_attr.values():
            for res in by_c.values():
                adj = res.get("need_adjusted")
                if not adj:
                    continue
                for e in adj["by_stratum"].values():
                    di = e["disparate_impact"]
                    if di["by_group"]:
                        di["worst_group"] = di["group"]
                        _recombine_di(di, e["not_assessed"])
                        di["group"] = di.pop("worst_group")
                for m in ("dp_difference", "disparate_impact"):
                    per = {s: e[m] for s, e in adj["by_stratum"].items()}
                    verdict = combine([e["verdict"] for e in per.values()])
                    vals = [(e["value"] if m == "dp_difference" else abs(math.log(e["value"])), s)
                            for s, e in per.items() if e["value"] is not None and e["value"] > 0]
                    fails = [s for s, e in per.items() if e["verdict"] == FAIL]
                    worst = fails[0] if fails else (max(vals)[1] if vals else None)
                    pick = per[worst] if worst else {"value": None, "ci": [None, None]}
                    if verdict == FAIL:
                        reason = f"above the tolerance within: {'; '.join(fails)}"
                    elif verdict == PASS:
                        reason = "inside the tolerance in every stratum"
                    else:
                        reason = "not every stratum reaches a verdict"
                    adj.setdefault("within_strata", {})[m] = {
                        "value": pick["value"], "ci": pick["ci"], "stratum": worst,
                        "group": pick.get("group") if m == "disparate_impact" else pick.get("lowest_group"),
                        "verdict": verdict, "reason": reason}
                adj["dp_difference"] = _pooled_verdict(adj["pooled"], "risk_difference")
                adj["disparate_impact"] = _pooled_verdict(adj["pooled"], "risk_ratio")


def audit_frame(recs: pd.DataFrame, *, sensitive: Sequence[str], policy_col: str | Mapping[str, str],
                label_col: str | None, classes: Sequence[ActionClass],
                intersections: str | Sequence[Sequence[str]] | None = "pairs", thresholds: Thresholds | None = None,
                n_boot: int = 1000, seed: int = 0, ci_level: float = 0.95, alpha: float = 0.05,
                correction: str = "holm", stay_col: str = "stay_id", reference_policy: str = "clinician",
                label_missing_reason: str | None = None, synthetic: bool = True,
                scope: Mapping[str, Any] | None = None, strata_col: str | None = None,
                strata_note: str | None = None) -> dict:
    """Audit ``recs`` (one row per (stay, step)) for demographic parity, equalized odds and
    disparate impact; see the module docstring. Returns a JSON-ready dict.

    ``policy_col``: one column, or ``{policy name: column}`` (e.g. ``{"model":
    "recommended_action", "clinician": "clinician_action"}``). A row whose action is negative
    belongs to no policy there: a table may stack each policy's own rows (e.g. rollouts of the
    same patients under each policy), the stays being shared. ``label_col``: the "needs
    treatment" action (the oracle's), or None (then equalized odds is reported as not
    available, with ``label_missing_reason``). ``strata_col``: each row's need stratum; with it,
    every class also gets the need-adjusted DP and DI (:mod:`cds.fairness.need`).
    """
    thresholds = thresholds or Thresholds()
    pols = _policies(policy_col)
    sensitive = list(dict.fromkeys(sensitive))
    _check_input(recs, sensitive=sensitive, pols=pols, classes=classes, n_boot=n_boot, stay_col=stay_col,
                 label_col=label_col, strata_col=strata_col)
    attr_sets = attribute_sets(sensitive, intersections)
    min_stays = thresholds.min_group_stays
    has_label = label_col is not None
    eo_reason = None if has_label else (label_missing_reason or "no label column: equalized odds needs a "
                                                                 "'needs treatment' label per row")
    pol_names = list(pols)
    stay_idx, stay_uniq = pd.factorize(recs[stay_col], sort=True)
    S = len(stay_uniq)
    V, layout = _indicators(recs, pols, label_col, classes)
    W = stay_weights(S, n_boot, seed)
    headline = [c for c in classes if c.headline] or list(classes)
    if strata_col:  # the need strata of the headline classes: their selections only (a narrow V)
        V_need, layout_need = _indicators(recs, pols, None, headline)

    audits: dict[str, dict[str, dict[str, ClassAudit]]] = {p: {} for p in pol_names}
    groups_out: dict[str, list] = {}
    codes: dict = {}  # each column's factorisation, shared by the attribute sets
    for cols in attr_sets:
        g = _grouping(recs, cols, stay_idx, V, W, min_stays, codes)
        groups_out[g.name] = [{"group": g.labels[x], "rows": int(g.rows[x]), "stays": int(g.stays[x])}
                              for x in range(g.n)]
        fl = _fairlearn_rates(recs, g.codes, g.n, pols, label_col, classes)
        gs = _grouping(recs, (*cols, strata_col), stay_idx, V_need, W, min_stays, codes) if strata_col else None
        for i, p in enumerate(pol_names):
            audits[p][g.name] = _audit_policy(g, layout, i, {m: (a[i] if a is not None else None)
                                                              for m, a in fl.items()}, classes,
                                              thresholds=thresholds, ci_level=ci_level, has_label=has_label,
                                              eo_reason=eo_reason)
            if gs is not None:
                _add_need_adjusted(audits[p][g.name], g, gs, layout_need, i, headline, thresholds=thresholds,
                                   ci_level=ci_level, note=strata_note)
    _judge_family(audits, alpha=alpha)
    for by_a in audits.values():
        for a_name, by_c in by_a.items():
            small = ", ".join(f"{x['group']} ({x['stays']} stays)" for x in groups_out[a_name] if x["stays"] < min_stays)
            for ca in by_c.values():
                _recombine_di(ca.result["disparate_impact"], small)
    results = {p: {a: {c: ca.result for c, ca in by_c.items()} for a, by_c in by_a.items()}
               for p, by_a in audits.items()}
    _combine_strata(results)
    _adjust_tests([(p, ca.test) for p in pol_names for by_c in audits[p].values() for ca in by_c.values()],
                  alpha=alpha, method=correction)
    findings = _findings(results, pol_names, attr_sets, headline, thresholds, has_label)
    summary = _summary(findings)
    comparison = _comparison(audits, results, reference_policy, attr_sets, headline, ci_level, has_label)
    n_small = {a: [g["group"] for g in gs if g["stays"] < min_stays] for a, gs in groups_out.items()}
    return jsonable({
        "schema": SCHEMA,
        "scope": {**(dict(scope) if scope else {}), "policies": dict(pols), "label": label_col,
                  "reference_policy": reference_policy if reference_policy in pols else None},
        "data": {"rows": int(len(recs)), "stays": int(S), "groups": groups_out,
                 "groups_not_assessed": {a: g for a, g in n_small.items() if g}},
        "attributes": [{"name": attribute_name(c), "columns": list(c), "intersection": len(c) > 1} for c in attr_sets],
        "classes": [c.to_dict() for c in classes],
        "settings": {"thresholds": thresholds.to_dict(),
                     "bootstrap": {"resamples": int(n_boot), "seed": int(seed), "unit": "stay", "ci_level": ci_level,
                                   "method": "percentile", "paired": "one set of resampled stays for all policies, "
                                                                    "attributes and classes"},
                     "verdicts": {"rule": VERDICT_RULE, "method": power.METHOD, "alpha": alpha,
                                  "family": "per policy: every attribute and intersection, every action class "
                                            "(per-action classes included) and every metric, every need "
                                            "stratum and every pooled need-adjusted comparison",
                                  "family_size": {p: _family_size(audits[p]) for p in pol_names},
                                  "mdd": f"minimum detectable difference at {power.POWER:.0%} power, one-sided, at "
                                         "the first Holm level alpha / family size, for the two smallest assessed "
                                         "groups (statsmodels NormalIndPower, effective sizes = rows / bootstrap "
                                         "design effect)"},
                     "tests": {"test": "chi-square of selection rates across assessed groups, Rao–Scott corrected "
                                       "by the mean bootstrap design effect (≥ 1)",
                               "correction": correction, "alpha": alpha}},
        "definitions": METRIC_DEFINITIONS,
        "equalized_odds": {"available": has_label, "label": label_col, "reason": eo_reason},
        "results": results,
        "findings": findings,
        "summary": summary,
        "comparison": comparison,
        "need_adjusted": _need_rows(results, pol_names, attr_sets, headline, strata_note) if strata_col else
        {"available": False, "reason": "no need strata for this cohort", "rows": []},
        "limitations": _limitations(has_label, eo_reason, n_small, min_stays, synthetic),
    })


def _check_same(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if not np.allclose(a, b, rtol=0, atol=1e-9, equal_nan=True):
        raise RuntimeError(f"internal error: fairlearn and the bootstrap totals disagree on the {what}")


def _disparate_impact(di_pt: np.ndarray, di_ci: tuple[np.ndarray, np.ndarray], ref_rate: float, ref: int,
                      labels: list[str], stays: np.ndarray, thresholds: Thresholds) -> dict:
    """Each group's DI against the reference group, its verdict, and the attribute's verdict."""
    min_stays = thresholds.min_group_stays
    band = thresholds.band("disparate_impact")
    by_group, verdicts = {}, []
    for g in range(len(labels)):
        if g == ref:
            continue
        lo, hi = di_ci[0][g], di_ci[1][g]
        v, why = judge(lo, hi, band=band, group_stays={labels[g]: int(stays[g]), labels[ref]: int(stays[ref])},
                       min_stays=min_stays)
        if not ref_rate > 0:
            v, why = INCONCLUSIVE, f"the reference group {labels[ref]} is never selected"
        by_group[labels[g]] = _est(di_pt[g], lo, hi, verdict=v, reason=why)
        verdicts.append(v)
    cand = [(abs(math.log(e["value"])) if e["value"] else math.inf, g) for g, e in by_group.items()
            if e["value"] is not None and stays[labels.index(g)] >= min_stays and stays[ref] >= min_stays]
    worst = max(cand)[1] if cand else None
    verdict = combine(verdicts) if verdicts else INCONCLUSIVE
    return {"reference": labels[ref], "reference_rate": _nan_to_none(ref_rate), "worst_group": worst,
            "value": by_group[worst]["value"] if worst else None,
            "ci": by_group[worst]["ci"] if worst else [None, None],
            "verdict": verdict, "reason": _di_reason(by_group, verdict, worst, labels[ref]), "by_group": by_group}


def _di_reason(di_g: dict, verdict: str, worst: str | None, ref: str) -> str:
    fails = [g for g, e in di_g.items() if e["verdict"] == FAIL]
    if verdict == FAIL:
        return f"95% CI outside the band vs {ref}: {', '.join(fails)}"
    if verdict == PASS:
        return f"every group's 95% CI inside the band vs {ref}"
    small = [g for g, e in di_g.items() if e["verdict"] == INCONCLUSIVE and e["reason"].startswith("too few")]
    unsure = [g for g, e in di_g.items() if e["verdict"] == INCONCLUSIVE and g not in small]
    parts = []
    if unsure:
        parts.append(f"CI crosses a band edge or is undefined vs {ref}: {', '.join(unsure)}")
    if small:
        parts.append(f"too few stays to assess: {', '.join(small)}")
    if not parts:
        return next((e["reason"] for e in di_g.values()), "no group to compare")
    return "; ".join(parts)


def _adjust_tests(tests: list[tuple[str, dict]], *, alpha: float, method: str) -> None:
    """Multiple-comparison correction across all ``(policy, test)`` of one policy (in place)."""
    for p in dict.fromkeys(t[0] for t in tests):
        mine = [t for q, t in tests if q == p and t.get("p_value") is not None]
        if not mine:
            continue
        reject, p_adj, _, _ = multipletests([t["p_value"] for t in mine], alpha=alpha, method=method)
        for t, r, pa in zip(mine, reject, p_adj):
            t["p_adjusted"] = float(pa)
            t["significant"] = bool(r)
            t["family_size"] = len(mine)


def _metric_entry(res: dict, metric: str) -> dict | None:
    if metric == "dp_difference":
        return res["demographic_parity"]["difference"]
    if metric == "eo_difference":
        eo = res["equalized_odds"]
        return eo["difference"] if eo.get("available") else None
    di = res["disparate_impact"]
    return {"value": di["value"], "ci": di["ci"], "verdict": di["verdict"], "reason": di["reason"],
            "group": di["worst_group"], "reference": di["reference"], "mdd": di.get("mdd"), "test": di.get("test")}


def _findings(results, pol_names, attr_sets, headline, thresholds, has_label) -> list[dict]:
    out = []
    for p in pol_names:
        for cols in attr_sets:
            a = attribute_name(cols)
            for c in headline:
                res = results[p][a][c.name]
                for m in HEADLINE_METRICS:
                    e = _metric_entry(res, m)
                    if e is None:
                        out.append({"policy": p, "attribute": a, "class": c.name, "metric": m, "value": None,
                                    "ci": [None, None], "band": list(thresholds.band(m)), "verdict": "NOT AVAILABLE",
                                    "reason": res["equalized_odds"].get("reason")})
                        continue
                    row = {"policy": p, "attribute": a, "class": c.name, "metric": m, "value": e["value"],
                           "ci": e["ci"], "band": list(thresholds.band(m)), "verdict": e["verdict"],
                           "reason": e["reason"], "mdd": e.get("mdd"), "test": e.get("test")}
                    if m == "disparate_impact":
                        row["group"], row["reference"] = e["group"], e["reference"]
                    out.append(row)
    return out


def _summary(findings: list[dict]) -> dict:
    """Per policy and attribute, one verdict per metric over the headline classes; and overall counts."""
    per: dict[str, dict] = {}
    for f in findings:
        if f["verdict"] == "NOT AVAILABLE":
            continue
        per.setdefault(f["policy"], {}).setdefault(f["attribute"], {}).setdefault(f["metric"], []).append(f["verdict"])
    by_attr = {p: {a: {m: combine(vs) for m, vs in ms.items()} for a, ms in attrs.items()} for p, attrs in per.items()}
    counts = {}
    for p, attrs in per.items():
        allv = [v for ms in attrs.values() for vs in ms.values() for v in vs]
        counts[p] = {"verdict": combine(allv), **{k: allv.count(k) for k in (PASS, FAIL, INCONCLUSIVE)}}
    return {"by_attribute": by_attr, "overall": counts}


def _comparison(audits: dict[str, dict[str, dict[str, ClassAudit]]], results: dict, reference: str, attr_sets,
                headline, ci_level: float, has_label: bool) -> dict:
    """Each other policy against the reference (the clinicians), per attribute, class and metric:
    the paired bootstrap of the difference of their disparities."""
    pol_names = list(audits)
    if reference not in pol_names or len(pol_names) < 2:
        return {"available": False, "reason": "needs the reference policy and at least one other policy",
                "rows": [], "by_metric": {}}
    rows = []
    metrics = [m for m in HEADLINE_METRICS if has_label or m != "eo_difference"]
    for p in pol_names:
        if p == reference:
            continue
        for cols in attr_sets:
            a = attribute_name(cols)
            for c in headline:
                for m in metrics:
                    mine, ref = audits[p][a][c.name].disparities[m], audits[reference][a][c.name].disparities[m]
                    delta_bt = mine.boot - ref.boot
                    with np.errstate(invalid="ignore"):
                        delta_pt = mine.point - ref.point
                    lo, hi = percentile_ci(delta_bt, ci_level)
                    em, er = _metric_entry(results[p][a][c.name], m), _metric_entry(results[reference][a][c.name], m)
                    effect = compare_effect(lo, hi, model_verdict=em["verdict"], clinician_verdict=er["verdict"])
                    rows.append({"policy": p, "reference": reference, "attribute": a, "class": c.name, "metric": m,
                                 "disparity": "|log DI| of the group farthest from 1" if m == "disparate_impact"
                                 else m,
                                 "policy_value": em["value"], "policy_ci": em["ci"], "policy_verdict": em["verdict"],
                                 "reference_value": er["value"], "reference_ci": er["ci"],
                                 "reference_verdict": er["verdict"],
                                 "delta": _est(delta_pt, lo, hi), "effect": effect, "statement": EFFECT_TEXT[effect]})
    by_metric = {}
    for m in metrics:
        eff = [r["effect"] for r in rows if r["metric"] == m]
        counts = {e: eff.count(e) for e in dict.fromkeys(eff)}
        by_metric[m] = {"counts": counts, "statement": _metric_statement(m, counts, len(eff))}
    return {"available": True, "reference": reference, "rows": rows, "by_metric": by_metric}


def _need_rows(results: dict, pol_names: list[str], attr_sets, headline, note: str | None) -> dict:
    """Per policy, attribute and headline class: the raw and the need-adjusted (pooled) DP and DI
    verdicts, whether a disparity survives adjustment for need, and the worst stratum beside them."""
    rows = []
    for p in pol_names:
        for cols in attr_sets:
            a = attribute_name(cols)
            for c in headline:
                res = results[p][a][c.name]
                adj = res["need_adjusted"]
                for metric, raw in (("dp_difference", res["demographic_parity"]["difference"]),
                                    ("disparate_impact", res["disparate_impact"])):
                    e = adj[metric]
                    key = need.adjustment(raw["verdict"], e["verdict"])
                    ws = adj["within_strata"][metric]
                    rows.append({"policy": p, "attribute": a, "class": c.name, "metric": metric,
                                 "raw_value": raw["value"], "raw_verdict": raw["verdict"],
                                 "estimator": e["estimator"], "value": e["value"], "ci": e["ci"], "pool": e["pool"],
                                 "group": e["group"], "reference": e["reference"], "direction": e["direction"],
                                 "verdict": e["verdict"], "reason": e["reason"], "adjustment": key,
                                 "statement": need.ADJUSTMENT_TEXT[key],
                                 "within_strata": {"value": ws["value"], "stratum": ws["stratum"],
                                                   "group": ws["group"], "verdict": ws["verdict"]}})
    counts = {p: {k: sum(1 for r in rows if r["policy"] == p and r["adjustment"] == k) for k in need.ADJUSTMENT_TEXT}
              for p in pol_names}
    return {"available": True, "note": note, "rows": rows, "counts": counts}


def _metric_statement(metric: str, counts: dict, total: int) -> str:
    names = {"dp_difference": "Demographic parity", "eo_difference": "Equalized odds",
             "disparate_impact": "Disparate impact"}
    parts = [f"{k} in {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])]
    return f"{names.get(metric, metric)}: of {total} (attribute, class) pairs, the model " + ", ".join(parts) + "."


def _limitations(has_label: bool, eo_reason: str | None, small: dict, min_stays: int,
                 synthetic: bool) -> list[str]:
    out = [
        ("Synthetic data: the cohort comes from a simulator whose clinician policy has a built-in bias "
         "(slower antibiotic escalation for one group); findings describe this simulation, not real patients."),
        ("The oracle's action is used as the 'needs treatment' label for equalized odds; it is a proxy of need "
         "computed from the simulator's latent state, not a clinical ground truth."),
        (f"Groups with fewer than {min_stays} stays are not assessed: their metrics are reported but their "
         "verdicts are INCONCLUSIVE, and a PASS is withheld for an attribute where some groups were not assessed."),
        ("Rows are 4-hour blocks; rates weight every block equally, so long stays weigh more. CIs and tests "
         "account for the clustering of blocks within stays (stay-level bootstrap, Rao–Scott correction)."),
        ("Parity of treatment rates is not the same as equity of care: groups may differ in need. Read demographic "
         "parity beside equalized odds, which conditions on need."),
        ("Only the attributes and intersections listed are audited; other attributes and higher-order "
         "intersections are not."),
    ]
    if not synthetic:
        out[0] = ("Logged data: the clinicians' actions are observational; the audit describes the recommendations "
                  "on this cohort's test split, whose groups may differ in case mix.")
    if not has_label:
        out[1] = f"Equalized odds is not available: {eo_reason}."
    n_small = sum(len(v) for v in small.values())
    if n_small:
        out.append(f"{n_small} group(s) across the audited attributes have fewer than {min_stays} stays.")
    return out
