"""Verdicts: PASS / FAIL / INCONCLUSIVE from a confidence interval, a band and group sizes.

The rule, in full (small pure functions, so a reviewer can check it at a glance):

* a group with fewer than ``min_stays`` stays is *not assessed*: the CI passed in
  must be computed over the assessed groups only;
* fewer than two assessed groups (one, for a ratio against a reference group that
  is itself assessed) -> INCONCLUSIVE: there is nothing to compare;
* the whole CI inside the pass band -> PASS, but INCONCLUSIVE when some groups were
  not assessed (a pass cannot vouch for groups it did not see);
* the whole CI outside the band -> FAIL (a disparity among adequately sized groups
  is real, whatever the small groups show);
* otherwise (the CI straddles a band edge, or is undefined) -> INCONCLUSIVE.

A tiny group can therefore never raise a FAIL on its own.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

PASS, FAIL, INCONCLUSIVE = "PASS", "FAIL", "INCONCLUSIVE"
VERDICTS = (PASS, FAIL, INCONCLUSIVE)

# How the model's disparity compares with the clinicians' (paired bootstrap of the difference).
AMPLIFIES, REDUCES, INHERITS, SIMILAR, UNCLEAR = "amplifies", "reduces", "inherits", "similar", "inconclusive"
EFFECTS = (AMPLIFIES, REDUCES, INHERITS, SIMILAR, UNCLEAR)


@dataclass(frozen=True)
class Thresholds:
    """The pass bands written into every audit report."""

    dp_difference: float = 0.10  # demographic parity difference: PASS band [0, 0.10]
    eo_difference: float = 0.10  # equalized odds difference (max of TPR and FPR differences): [0, 0.10]
    di_band: tuple[float, float] = (0.8, 1.25)  # disparate impact ratio band (four-fifths rule)
    min_group_stays: int = 30  # groups with fewer stays are not assessed

    def __post_init__(self):
        lo, hi = self.di_band
        if not (0 < lo <= 1 <= hi):
            raise ValueError(f"di_band must satisfy 0 < low <= 1 <= high, got {self.di_band}")
        if self.dp_difference <= 0 or self.eo_difference <= 0:
            raise ValueError("dp_difference and eo_difference must be positive")
        if self.min_group_stays < 1:
            raise ValueError("min_group_stays must be at least 1")

    def band(self, metric: str) -> tuple[float, float]:
        if metric == "dp_difference":
            return (0.0, self.dp_difference)
        if metric in ("eo_difference", "tpr_difference", "fpr_difference"):
            return (0.0, self.eo_difference)
        if metric == "disparate_impact":
            return tuple(self.di_band)
        raise KeyError(metric)

    def to_dict(self) -> dict:
        return {"dp_difference": [0.0, self.dp_difference], "eo_difference": [0.0, self.eo_difference],
                "disparate_impact": list(self.di_band), "min_group_stays": self.min_group_stays}


def _finite(*xs) -> bool:
    return all(x is not None and isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


def ci_verdict(low: float, high: float, band: tuple[float, float]) -> str:
    """PASS if ``[low, high]`` lies inside ``band``, FAIL if wholly outside, else INCONCLUSIVE."""
    if not _finite(low, high) or low > high:
        return INCONCLUSIVE
    b_lo, b_hi = band
    if b_lo <= low and high <= b_hi:
        return PASS
    if high < b_lo or low > b_hi:
        return FAIL
    return INCONCLUSIVE


def judge(low: float, high: float, *, band: tuple[float, float], group_stays: Mapping[str, int],
          min_stays: int, unit: str = "stays") -> tuple[str, str]:
    """The verdict and its one-line reason for a metric whose CI ``[low, high]`` was
    computed over the groups in ``group_stays`` that have at least ``min_stays`` stays."""
    small = {g: int(n) for g, n in group_stays.items() if n < min_stays}
    assessed = [g for g, n in group_stays.items() if n >= min_stays]
    small_txt = ", ".join(f"{g} ({n} {unit})" for g, n in sorted(small.items(), key=lambda kv: str(kv[0])))
    if len(assessed) < 2:
        why = f"too few stays to assess: {small_txt} < {min_stays}" if small else "fewer than two groups"
        return INCONCLUSIVE, why
    if not _finite(low, high):
        return INCONCLUSIVE, "the confidence interval is undefined (no events in a group)"
    v = ci_verdict(low, high, band)
    band_txt = f"[{band[0]:g}, {band[1]:g}]"
    ci_txt = f"95% CI [{low:.3f}, {high:.3f}]"
    if v == PASS:
        if small:
            return INCONCLUSIVE, (f"{ci_txt} inside {band_txt} for groups with ≥ {min_stays} {unit}; "
                                  f"not assessed: {small_txt}")
        return PASS, f"{ci_txt} inside {band_txt}"
    if v == FAIL:
        return FAIL, f"{ci_txt} outside {band_txt}"
    return INCONCLUSIVE, f"{ci_txt} crosses the edge of {band_txt}"


def combine(verdicts: Iterable[str]) -> str:
    """One verdict from many: FAIL if any fails, PASS if all pass, else INCONCLUSIVE."""
    vs = list(verdicts)
    if not vs:
        return INCONCLUSIVE
    if FAIL in vs:
        return FAIL
    if all(v == PASS for v in vs):
        return PASS
    return INCONCLUSIVE


def compare_effect(delta_low: float, delta_high: float, *, model_verdict: str, clinician_verdict: str) -> str:
    """Does the model amplify, reduce or inherit the clinicians' disparity?

    ``[delta_low, delta_high]`` is the CI of (model disparity − clinician disparity),
    from a paired bootstrap (same resampled stays for both policies), for a disparity
    where larger is worse (a difference, or ``|log DI|``).
    """
    if not _finite(delta_low, delta_high):
        return UNCLEAR
    if delta_low > 0:
        return AMPLIFIES
    if delta_high < 0:
        return REDUCES
    if model_verdict == PASS and clinician_verdict == PASS:
        return SIMILAR
    return INHERITS


EFFECT_TEXT = {
    AMPLIFIES: "the model amplifies the clinicians' disparity (the whole CI of model − clinician is above 0)",
    REDUCES: "the model reduces the clinicians' disparity (the whole CI of model − clinician is below 0)",
    INHERITS: "the model inherits the clinicians' disparity (no clear difference; the CI of model − clinician contains 0)",
    SIMILAR: "neither policy shows a disparity beyond the threshold, and they do not differ clearly",
    UNCLEAR: "cannot be compared (groups too small or the metric undefined)",
}
