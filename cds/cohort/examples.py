"""A small table in the AI Clinician's MIMICtable layout, for trying ``cds cohort import
--format aiclinician`` without MIMIC access (the tests and ``benchmarks/bench_ope.py
imported`` use it).

Each stay has 3-6 four-hourly blocs; fluids and vasopressor doses depend on the mean blood
pressure of the bloc, and 90-day mortality on the first heart rate and the mean fluids
given. The numbers are made up: they exercise the import, training and off-policy
evaluation paths, and say nothing about patients.
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def aiclinician_example(n_stays: int = 150, seed: int = 0) -> pd.DataFrame:
    """``n_stays`` stays (icustayid 300000 + i) in the MIMICtable layout, drawn with ``seed``."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_stays):
        n = int(rng.integers(3, 7))
        hr0 = rng.normal(95, 15)
        fluids = []
        for b in range(n):
            mbp = rng.normal(72, 8)
            fluid = max(0.0, rng.normal(40 if mbp < 70 else 10, 15)) * (rng.random() < 0.7)
            vaso = max(0.0, rng.normal(0.1 if mbp < 65 else 0.0, 0.05)) * (rng.random() < 0.5)
            fluids.append(fluid)
            rows.append({"bloc": b + 1, "icustayid": 300000 + i, "charttime": 7_000_000 + 14_400 * (i * 10 + b),
                         "gender": i % 2, "age": float(rng.uniform(30, 85) * 365.25),
                         "HR": hr0 + rng.normal(0, 5) - 3 * b, "SysBP": mbp + 35, "MeanBP": mbp, "DiaBP": mbp - 15,
                         "RR": rng.normal(18, 3), "SpO2": float(np.clip(rng.normal(96, 2), 80, 100)),
                         "Temp_C": rng.normal(37.4, 0.5), "GCS": 15.0, "Creatinine": rng.uniform(0.6, 2.5),
                         "input_4hourly": fluid, "max_dose_vaso": vaso})
        died = int(rng.random() < 1 / (1 + np.exp(-(hr0 - 100) / 10 + np.mean(fluids) / 40)))
        for r in rows[-n:]:
            r["mortality_90d"] = died
    return pd.DataFrame(rows)
