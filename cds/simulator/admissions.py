"""Admissions of a synthetic cohort's patients, read back from its ground-truth tables,
so that any policy can be replayed from the same patients (counterfactual rollouts)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cohort.catalog import age_band
from ..cohort.store import Cohort
from ..errors import CdsInputError
from . import physiology as phys


@dataclass(frozen=True)
class Admissions:
    stay_id: np.ndarray
    params: phys.PatientParams
    state: phys.LatentState
    demographics: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.stay_id)

    def take(self, idx) -> "Admissions":
        idx = np.asarray(idx)
        return Admissions(self.stay_id[idx], self.params.take(idx), self.state.take(idx),
                          {k: v[idx] for k, v in self.demographics.items()})

    def resample(self, n: int, rng: np.random.Generator) -> "Admissions":
        """``n`` admissions drawn with replacement (e.g. 20,000 episodes from the test patients)."""
        return self.take(rng.integers(0, len(self), n))


def admissions(cohort: Cohort, stay_ids=None) -> Admissions:
    if not cohort.has_simulator:
        raise CdsInputError(f"cohort {cohort.name!r} is {cohort.kind!r}: it has no simulator ground truth")
    params = cohort.tables["truth_params"].set_index("stay_id")
    latent = cohort.tables["truth_latent"]
    first = latent[latent["bloc"] == 0].set_index("stay_id")
    ids = params.index.to_numpy() if stay_ids is None else np.asarray(stay_ids)
    missing = np.setdiff1d(ids, params.index.to_numpy())
    if len(missing):
        raise CdsInputError(f"cohort {cohort.name!r}: no ground truth for stay_id {missing[:5].tolist()}")
    p = params.loc[ids]
    f = first.loc[ids]
    stays = cohort.tables["icustays"].merge(cohort.tables["patients"], on="subject_id").set_index("stay_id").loc[ids]
    demo = {k: stays[k].to_numpy() for k in ("gender", "anchor_age", "race", "weight", "elixhauser", "re_admission")}

    demo["age_band"] = age_band(demo["anchor_age"])
    return Admissions(
        stay_id=ids,
        params=phys.PatientParams(**{k: p[k].to_numpy(float) for k in phys.PARAM_NAMES}),
        state=phys.LatentState(**{k: f[k].to_numpy(float) for k in phys.LATENT_NAMES}),
        demographics=demo,
    )
