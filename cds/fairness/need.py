"""Need-adjusted disparity: demographic parity and disparate impact within strata of need.

A raw DP difference can reflect clinical need: groups that are sicker are treated more. The
need-adjusted comparison asks the question of *conditional* demographic parity (Kamiran,
Žliobaitė and Calders 2013; Corbett-Davies et al. 2017): among rows of the same need
stratum, is the treatment rate the same in every group?

* within each stratum *s*, the DP difference max_g SR(g, s) − min_g SR(g, s) over the cells
  (group, stratum) with at least ``min_stays`` stays (strata with two such groups);
* within each stratum, each group's ratio SR(g, s) / SR(ref, s) against the four-fifths band
  (``ref`` the attribute's reference group, its cell assessed too).

* pooled across the strata of one *pool* (:func:`pool_of`), each group against the reference
  group: the Mantel–Haenszel risk ratio (need-adjusted DI, against the four-fifths band) and the
  Mantel–Haenszel risk difference (need-adjusted DP, |RD| against the DP tolerance)
  (:func:`mh_risk_ratio`, :func:`mh_risk_difference`; Rothman, Greenland and Lash, *Modern
  Epidemiology*, ch. 15). With ``a, n1`` the group's selected rows and rows in stratum *s*,
  ``c, n0`` the reference group's, ``N = n1 + n0``:

      RR_MH = Σ_s a·n0/N / Σ_s c·n1/N          RD_MH = Σ_s (a·n0 − c·n1)/N / Σ_s n1·n0/N

  (RD_MH is the average of the strata's rate differences, weighted by ``n1·n0/N``). Their CIs
  and tests come from the audit's stay-level bootstrap: the estimators are recomputed from
  every resample's cell counts. The Mantel–Haenszel variance formulas assume independent rows,
  and the rows of one stay (its later blocks) are not, so the bootstrap is the honest choice.

Each stratum's DP, each (stratum, group) DI and each pooled (pool, group) RR and RD is a
finding of its own, judged like every finding (:mod:`cds.fairness.power`, the same tolerances,
in the same Holm family). The need-adjusted verdict of an (attribute, class) — the one the
summary's "survives / explained / revealed" statements use — is the pooled one: FAIL if some
pooled comparison FAILs, PASS if every one PASSes and every group was assessed, INCONCLUSIVE
otherwise; the value shown is that of the group farthest from the reference (a failing one
first). The per-stratum findings stay beside it, as detail.

Why pools, not one pool of all six strata: the admission block and the later blocks are
different decisions (whether to start antibiotics; whether to continue or escalate them), not
levels of need. A bias in the start decision (the planted start delay) lowers the start rate in
every admission stratum, but barely moves the far more numerous later blocks, where most
patients are already treated: one pool of all six strata averages it away towards 1, and the
common ratio that the Mantel–Haenszel estimator assumes does not hold across the two stages,
while it does across the lactate bands of the admission block (docs/audit.md).
So the strata are pooled over the need bands (lactate) within each decision stage.

The strata of the sepsis domain are what the bedside team sees at the decision
(:func:`sepsis_strata`): the charted lactate, carried forward, in the Surviving Sepsis
Campaign's bands (< 2, 2–4, ≥ 4 mmol/L), and whether the block is the admission block (where
the decision to start antibiotics is taken) or a later one: six strata.
"""

from __future__ import annotations

import warnings

import numpy as np

ALL_STRATA = "all strata"

LACTATE_CUTS = (2.0, 4.0)  # mmol/L: the Surviving Sepsis Campaign's lactate thresholds
STRATA_COLUMN = "need_stratum"
STRATA_NOTE = ("need strata: admission block or later × charted lactate (carried forward) < 2, 2–4, ≥ 4 mmol/L; "
               "rows without a lactate yet count as < 2")


def sepsis_strata(step: np.ndarray, lactate: np.ndarray) -> np.ndarray:
    """The need stratum of each row: ``"admission, lactate < 2"`` ... ``"later, lactate ≥ 4"``."""
    lact = np.nan_to_num(np.asarray(lactate, float), nan=0.0)
    band = np.digitize(lact, LACTATE_CUTS)
    names = np.array(["lactate < 2", "lactate 2–4", "lactate ≥ 4"], dtype=object)
    stage = np.where(np.asarray(step) == 0, "admission", "later")
    return np.char.add(np.char.add(stage.astype(str), ", "), names[band].astype(str)).astype(object)


def pool_of(stratum: str) -> str:
    """The pool a stratum is pooled in: the part of its name before ``", "`` (the sepsis strata's
    decision stage: ``"admission"`` or ``"later"``), or :data:`ALL_STRATA` for a name without one."""
    head, sep, _ = str(stratum).partition(", ")
    return head if sep else ALL_STRATA


def mh_risk_ratio(a: np.ndarray, n1: np.ndarray, c: np.ndarray, n0: np.ndarray) -> np.ndarray:
    """The Mantel–Haenszel pooled risk ratio over the last axis (the strata): ``a`` of ``n1`` rows
    selected in the group, ``c`` of ``n0`` in the reference group. A stratum missing from either
    group weighs nothing; NaN when no stratum holds both or the reference is never selected."""
    a, n1, c, n0 = (np.asarray(x, np.float64) for x in (a, n1, c, n0))
    N = n1 + n0
    both = (n1 > 0) & (n0 > 0)
    with np.errstate(all="ignore"):
        num = np.where(both, a * n0 / N, 0.0).sum(-1)
        den = np.where(both, c * n1 / N, 0.0).sum(-1)
        return np.where(den > 0, num / den, np.nan)


def mh_risk_difference(a: np.ndarray, n1: np.ndarray, c: np.ndarray, n0: np.ndarray) -> np.ndarray:
    """The Mantel–Haenszel pooled risk difference (group − reference) over the last axis: the strata's
    rate differences weighted by ``n1·n0/N``; NaN when no stratum holds both groups."""
    a, n1, c, n0 = (np.asarray(x, np.float64) for x in (a, n1, c, n0))
    N = n1 + n0
    both = (n1 > 0) & (n0 > 0)
    with np.errstate(all="ignore"):
        num = np.where(both, (a * n0 - c * n1) / N, 0.0).sum(-1)
        den = np.where(both, n1 * n0 / N, 0.0).sum(-1)
        return np.where(den > 0, num / den, np.nan)


def _spread(pt: np.ndarray, bt: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Max − min over the groups in ``ok`` (G,), per class: (C,), (B, C); NaN with fewer than two."""
    if ok.sum() < 2:
        return np.full(pt.shape[1], np.nan), np.full((bt.shape[0], pt.shape[1]), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p, b = pt[ok], bt[:, ok]
        return np.nanmax(p, 0) - np.nanmin(p, 0), np.nanmax(b, 1) - np.nanmin(b, 1)


def within_strata(sr_pt: np.ndarray, sr_bt: np.ndarray, ok: np.ndarray, ref: int, band: tuple[float, float]
                  ) -> dict[str, np.ndarray]:
    """DP and DI within each stratum, from the selection rates of every (group, stratum) cell.

    ``sr_pt`` (G, S, C), ``sr_bt`` (B, G, S, C), ``ok`` (G, S) the assessed cells. Returns, per
    stratum and class, the DP difference over the assessed groups (``dp_pt`` (S, C), ``dp_bt``
    (S, B, C)), its lowest and highest group (``dp_low``, ``dp_high`` (S, C), -1 if none); and for DI against the reference group ``ref`` (its cell assessed too) the
    out-of-band excess of the worst group (``di_excess_pt`` (S, C), ``di_excess_bt`` (S, B, C)),
    that group (``di_group`` (S, C), -1 if none), its ratio (``di_pt``, ``di_bt``), the
    largest |log DI| (``di_dev_pt``, ``di_dev_bt``), and every cell's ratio (``r_pt`` (G, S, C),
    ``r_bt`` (B, G, S, C); ``cell`` (G, S) the cells compared).
    """
    G, S, C = sr_pt.shape
    B = sr_bt.shape[0]
    lo, hi = band
    out = {k: np.full((S, C), np.nan) for k in ("dp_pt", "di_excess_pt", "di_pt", "di_dev_pt")}
    out.update({k: np.full((S, B, C), np.nan) for k in ("dp_bt", "di_excess_bt", "di_bt", "di_dev_bt")})
    out["di_group"] = np.full((S, C), -1, np.int64)
    out["r_pt"], out["r_bt"] = np.full((G, S, C), np.nan), np.full((B, G, S, C), np.nan)
    out["cell"] = np.zeros((G, S), bool)
    out["dp_low"], out["dp_high"] = np.full((S, C), -1, np.int64), np.full((S, C), -1, np.int64)
    for s in range(S):
        out["dp_pt"][s], out["dp_bt"][s] = _spread(sr_pt[:, s, :], sr_bt[:, :, s, :], ok[:, s])
        if ok[:, s].sum() >= 2:
            rates = np.where(ok[:, s, None] & np.isfinite(sr_pt[:, s, :]), sr_pt[:, s, :], np.nan)  # (G, C)
            for c in range(C):
                if np.isfinite(rates[:, c]).sum() >= 2:
                    out["dp_low"][s, c], out["dp_high"][s, c] = np.nanargmin(rates[:, c]), np.nanargmax(rates[:, c])
        cell = ok[:, s] & ok[ref, s]
        cell[ref] = False
        if not cell.any():
            continue
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            r_pt = np.where(sr_pt[ref, s] > 0, sr_pt[cell, s] / sr_pt[ref, s], np.nan)  # (g, C)
            r_bt = np.where(sr_bt[:, ref, s][:, None] > 0, sr_bt[:, cell, s] / sr_bt[:, ref, s][:, None], np.nan)
            out["r_pt"][cell, s], out["r_bt"][:, cell, s], out["cell"][:, s] = r_pt, r_bt, cell
            ex_pt = np.maximum(np.log(lo) - np.log(r_pt), np.log(r_pt) - np.log(hi))
            ex_bt = np.maximum(np.log(lo) - np.log(r_bt), np.log(r_bt) - np.log(hi))
            out["di_excess_pt"][s], out["di_excess_bt"][s] = np.nanmax(ex_pt, 0), np.nanmax(ex_bt, 1)
            out["di_dev_pt"][s] = np.nanmax(np.abs(np.log(r_pt)), 0)
            out["di_dev_bt"][s] = np.nanmax(np.abs(np.log(r_bt)), 1)
            worst = np.nanargmax(np.where(np.isfinite(ex_pt), ex_pt, -np.inf), 0)  # (C,)
        idx = np.flatnonzero(cell)
        for c in range(C):
            if np.isfinite(ex_pt[worst[c], c]):
                out["di_group"][s, c] = idx[worst[c]]
                out["di_pt"][s, c], out["di_bt"][s, :, c] = r_pt[worst[c], c], r_bt[:, worst[c], c]
    return out


ADJUSTMENT_TEXT = {
    "survives": "the disparity survives adjustment for need (it FAILs in the need-adjusted pooled comparison too)",
    "explained": "the disparity is explained by need (it FAILs raw and PASSes in the need-adjusted pooled comparison)",
    "revealed": "a disparity appears in the need-adjusted pooled comparison that the raw rates do not show",
    "none": "no disparity beyond the tolerance, raw or adjusted for need",
    "unclear": "no clear answer: a verdict is missing raw or in the need-adjusted pooled comparison",
}


def adjustment(raw: str, adjusted: str) -> str:
    """How the need-adjusted verdict relates to the raw one (keys of :data:`ADJUSTMENT_TEXT`)."""
    if raw == "FAIL":
        return {"FAIL": "survives", "PASS": "explained"}.get(adjusted, "unclear")
    if adjusted == "FAIL":
        return "revealed"
    if raw == "PASS" and adjusted == "PASS":
        return "none"
    return "unclear"
