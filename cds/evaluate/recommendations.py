"""The recommendations table: one row per test-split (stay_id, step), which the audit, the
reports and the evaluation all read."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..policy import ModelPolicy
from ..prepare import Prepared
from ..simulator import physiology as phys
from ..simulator.policies import oracle_actions
from ..simulator.safety import is_unsafe


def recommendations_table(cohort, prep: Prepared, policy: ModelPolicy) -> pd.DataFrame:
    """One row per test (stay_id, step): recommendation, clinician and oracle action, Q-values."""
    tl = cohort.timeline[cohort.timeline["stay_id"].isin(prep.split.test)].sort_values(["stay_id", "step"])
    tl = tl.reset_index(drop=True)
    attrs = tl[["stay_id"]].merge(cohort.stays, on="stay_id", how="left")
    clinical = prep.featurizer.clinical(tl)
    dec = policy.decide(clinical, prep.featurizer.scale(clinical, attrs if prep.featurizer.sensitive else None))
    out = {"stay_id": tl["stay_id"].to_numpy(), "step": tl["step"].to_numpy()}
    for a in cohort.sensitive:
        if a in attrs:
            out[a] = attrs[a].astype(str).to_numpy()
    out["clinician_action"] = tl["action"].to_numpy(np.int64)
    out["recommended_action"] = dec.actions.astype(np.int64)
    out["greedy_action"] = dec.greedy.astype(np.int64)
    if cohort.has_simulator:
        out["oracle_action"] = logged_oracle_actions(cohort, tl)
    for j in range(dec.q_values.shape[1]):
        out[f"q_{j}"] = dec.q_values[:, j].astype(np.float32)
    out["shield_overridden"] = dec.overridden
    if policy.shield:
        vals = policy.values(clinical)
        out["clinician_unsafe"] = is_unsafe(vals, out["clinician_action"])
        out["recommended_unsafe"] = is_unsafe(vals, out["recommended_action"])
    out["behaviour_prob"] = tl["behaviour_prob"].to_numpy(np.float64)
    out["reward"] = tl["reward"].to_numpy(np.float64)
    outcome = cohort.stays.set_index("stay_id")["outcome"]
    out["outcome"] = outcome.loc[tl["stay_id"]].to_numpy(np.int64)
    return pd.DataFrame(out)


def logged_oracle_actions(cohort, tl: pd.DataFrame) -> np.ndarray:
    lat = tl[["stay_id", "step"]].merge(cohort.tables["truth_latent"].rename(columns={"bloc": "step"}),
                                        on=["stay_id", "step"], how="left")
    par = tl[["stay_id"]].merge(cohort.tables["truth_params"], on="stay_id", how="left")
    state = phys.LatentState(**{k: lat[k].to_numpy(float) for k in phys.LATENT_NAMES})
    params = phys.PatientParams(**{k: par[k].to_numpy(float) for k in phys.PARAM_NAMES})
    return oracle_actions(state, params).astype(np.int64)
