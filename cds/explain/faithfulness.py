"""Are the explanations faithful? Deletion curves and alignment with the simulator's truth.

Deletion (pixel flipping for tabular states): rank a state's clinical features by an
explanation, replace the top k by their training medians, and measure how much Q(s, a)
of the recommended action a drops and how often the (shielded) recommendation changes,
for k = 1..10. Rankings: LRP relevance (largest positive first: the evidence *for*
Q(s, a)), |LRP| (largest magnitude first), attention (largest first) and random (a
seeded permutation per state). A faithful ranking drops Q faster than random.

Alignment: the share of the top-k features (LRP by |relevance|, attention by weight) that
are among the variables through which the recommended treatments act in the simulator
(``EFFECT_DRIVERS``), against the chance rate |drivers(a)| / F of k features drawn at
random.

``EFFECT_DRIVERS`` is read off ``cds.simulator.physiology``: antibiotics lower the
infection burden I (``antibiotic_effect``, ``step_latent``), and I shows mainly in
temperature (36.9 + 2.2 I / (0.6 + I)), white cells (8 + 7 I), lactate (+0.7 I), heart
rate (+14 I) and glucose (+35 I); doses above half-maximal (levels 3 and 4) also injure
the kidneys (``nephrotoxicity`` -> R), which shows in creatinine (x (1 + 1.1 R)), BUN
(x (1 + 1.6 R)), urine output (/ (1 + 1.3 R)) and potassium (+0.45 R). Fluids raise the
volume V (``FLUID_DV``), which shows in the blood pressures (MAP + 14 min(V, 0.3); SysBP
and DiaBP follow MAP), heart rate (+10 max(-V, 0)), lactate (+0.3 max(-V, 0)) and urine
output (x (1 + 0.3 V)); volume above the patient's overload point floods the lungs
(dL = 0.3 max(V - v_ovl, 0) -> L), which shows in SpO2 (-3.5 L), PaO2/FiO2
(430 / (1 + 0.9 L)), PaO2, FiO2 (+0.22 L) and the respiratory rate (+4 L). Variables that
move only weakly or indirectly with a treatment (e.g. sodium, albumin, platelets) are
left out.

The drivers of an action are those of the treatments it gives: antibiotics (level >= 1:
infection; level >= 3: also kidneys) and fluids (level >= 1: volume and lungs, since any
fluid can overload). Withholding both treatments (action 0) is a decision about both, so
its drivers are all of them.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..cohort.catalog import FLUID_LEVELS, N_ACTIONS, decode_action

EFFECT_DRIVERS: dict[str, dict[str, tuple[str, ...]]] = {
    "antibiotics": {
        "infection": ("Temp_C", "WBC_count", "Arterial_lactate", "HR", "Glucose"),
        "kidneys_high_dose": ("Creatinine", "BUN", "Urine_output", "Potassium"),
    },
    "fluids": {
        "volume": ("MeanBP", "SysBP", "DiaBP", "HR", "Arterial_lactate", "Urine_output"),
        "lungs_overload": ("SpO2", "PaO2_FiO2", "paO2", "FiO2_1", "RR"),
    },
}
HIGH_DOSE_LEVEL = 3  # DOSE[3] = 0.75 > 0.5: nephrotoxic
K_MAX = 10
ALIGN_K = (1, 3, 5)
ALL_DRIVERS = frozenset(v for groups in EFFECT_DRIVERS.values() for names in groups.values() for v in names)


def drivers_of_action(action: int) -> frozenset[str]:
    """The variables through which the treatments of ``action`` act (see the module docstring)."""
    ab, fl = decode_action(int(action))
    out: set[str] = set()
    if ab >= 1:
        out |= set(EFFECT_DRIVERS["antibiotics"]["infection"])
    if ab >= HIGH_DOSE_LEVEL:
        out |= set(EFFECT_DRIVERS["antibiotics"]["kidneys_high_dose"])
    if fl >= 1:
        out |= set(EFFECT_DRIVERS["fluids"]["volume"]) | set(EFFECT_DRIVERS["fluids"]["lungs_overload"])
    return frozenset(out) if out else ALL_DRIVERS


def alignment_applies(features, n_actions: int) -> bool:
    """The ground truth speaks of the sepsis simulator's actions and variables."""
    return n_actions == N_ACTIONS and FLUID_LEVELS == 3 and ALL_DRIVERS <= set(features)


def rankings(relevance: np.ndarray, attention: np.ndarray | None, n_clinical: int, *, seed: int = 0) -> dict:
    """Per-state feature orders (B, n_clinical), most important first, for each method."""
    R = relevance[:, :n_clinical]
    out = {
        "lrp": np.argsort(-R, axis=1, kind="stable"),
        "lrp_abs": np.argsort(-np.abs(R), axis=1, kind="stable"),
    }
    if attention is not None:
        out["attention"] = np.argsort(-attention[:, :n_clinical], axis=1, kind="stable")
    rng = np.random.default_rng(seed)
    out["random"] = np.argsort(rng.random(R.shape), axis=1)
    return out


def deletion_curves(
    explainer,
    clinical: np.ndarray,
    *,
    scaled: np.ndarray | None = None,
    stay_attrs=None,
    k_max: int = K_MAX,
    seed: int = 0,
) -> dict:
    """Drop in Q(s, a) and rate of changed recommendations after replacing the top-k features
    (k = 1..k_max) by their training medians, per ranking method.

    Returns ``{"k": [...], "n_states": N, "methods": {m: {"q_drop": [...], "action_change": [...]}},
    "mean_q": mean Q(s, a)}``; q_drop is the mean of Q(s, a) - Q(s', a) in Q units.
    """
    feat = explainer.featurizer
    clinical = np.asarray(clinical, dtype=np.float64)
    if scaled is None:
        scaled = feat.scale(clinical, stay_attrs)
    nc = len(feat.features)
    dec, res = explainer.decide_and_relevance(clinical, scaled)
    a = dec.actions
    rows = np.arange(len(a))
    q0 = res.target
    med = np.asarray(feat.medians, dtype=np.float64)
    med_scaled = feat.scale(med[None, :], _one_row_attrs(feat))[0, :nc]
    k_max = min(k_max, nc)
    out = {"k": list(range(1, k_max + 1)), "n_states": int(len(a)), "mean_q": float(q0.mean()), "methods": {}}
    for name, order in rankings(res.relevance, res.attention, nc, seed=seed).items():
        drops, changes = [], []
        for k in range(1, k_max + 1):
            mask = np.zeros((len(a), nc), bool)
            mask[rows[:, None], order[:, :k]] = True
            c2 = np.where(mask, med, clinical)
            s2 = scaled.copy()
            s2[:, :nc] = np.where(mask, med_scaled, scaled[:, :nc])
            d2 = explainer.decide(c2, s2)
            drops.append(float((q0 - d2.q_values[rows, a]).mean()))
            changes.append(float((d2.actions != a).mean()))
        out["methods"][name] = {"q_drop": drops, "action_change": changes}
    return out


def _one_row_attrs(feat):
    if not feat.sensitive:
        return None

    return pd.DataFrame({a: [feat.categories[a][0]] for a in feat.sensitive})


def alignment(
    explainer, clinical: np.ndarray, *, scaled: np.ndarray | None = None, stay_attrs=None, ks=ALIGN_K
) -> dict | None:
    """Share of the top-k LRP (|R|) and attention features that are effect drivers of the
    recommended action, with the chance rate; None outside the sepsis domain."""
    feat = explainer.featurizer
    names = list(feat.features)
    if not alignment_applies(names, explainer.policy.n_actions):
        return None
    clinical = np.asarray(clinical, dtype=np.float64)
    if scaled is None:
        scaled = feat.scale(clinical, stay_attrs)
    nc = len(names)
    dec, res = explainer.decide_and_relevance(clinical, scaled)
    is_driver = np.zeros((explainer.policy.n_actions, nc), bool)
    for act in range(explainer.policy.n_actions):
        d = drivers_of_action(act)
        is_driver[act] = [n in d for n in names]
    D = is_driver[dec.actions]  # (B, nc)
    chance = float(D.mean())
    order = rankings(res.relevance, res.attention, nc)
    out = {"k": list(ks), "n_states": int(len(D)), "chance": [chance] * len(ks)}
    methods = {"lrp": order["lrp_abs"], **({"attention": order["attention"]} if "attention" in order else {})}
    for name, o in methods.items():
        out[name] = [float(np.take_along_axis(D, o[:, :k], axis=1).mean()) for k in ks]
    return out
