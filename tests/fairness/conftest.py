import numpy as np
import pandas as pd
import pytest


def make_table(spec, *, seed=0, rows_per_stay=10, attr="g"):
    """A recommendations table from ``{group: (n_stays, p_model, p_clinician)}``.

    Each row's action is 1 ("treated") with the group's probability, else 0; the
    oracle treats half the rows at random.
    """
    rng = np.random.default_rng(seed)
    frames, sid = [], 0
    for group, (n_stays, p_model, p_clin) in spec.items():
        n = n_stays * rows_per_stay
        frames.append(pd.DataFrame({
            "stay_id": np.repeat(np.arange(sid, sid + n_stays), rows_per_stay),
            "step": np.tile(np.arange(rows_per_stay), n_stays),
            attr: group,
            "recommended_action": (rng.random(n) < p_model).astype(int),
            "clinician_action": (rng.random(n) < p_clin).astype(int),
            "oracle_action": (rng.random(n) < 0.5).astype(int),
        }))
        sid += n_stays
    return pd.concat(frames, ignore_index=True)


@pytest.fixture
def random_recs():
    """A small sepsis-like table: 90 stays, 15 actions, three attributes, clinician biased for BLACK."""
    rng = np.random.default_rng(7)
    n_stays = 90
    lens = rng.integers(4, 12, n_stays)
    stay = np.repeat(np.arange(1000, 1000 + n_stays), lens)
    per_stay = pd.DataFrame({"stay_id": np.arange(1000, 1000 + n_stays),
                             "gender": rng.choice(["F", "M"], n_stays),
                             "age_band": rng.choice(["18-44", "45-64", "65-79", "80+"], n_stays),
                             "race": rng.choice(["WHITE", "BLACK", "ASIAN"], n_stays, p=[0.6, 0.3, 0.1])})
    recs = pd.DataFrame({"stay_id": stay, "step": np.concatenate([np.arange(k) for k in lens])})
    recs = recs.merge(per_stay, on="stay_id", how="left")
    n = len(recs)
    recs["oracle_action"] = rng.integers(0, 15, n)
    recs["recommended_action"] = np.where(rng.random(n) < 0.6, recs["oracle_action"], rng.integers(0, 15, n))
    clin = np.where(rng.random(n) < 0.5, recs["oracle_action"], rng.integers(0, 15, n))
    slow = (recs["race"] == "BLACK").to_numpy() & (clin >= 9) & (rng.random(n) < 0.5)
    recs["clinician_action"] = np.where(slow, clin - 6, clin)
    return recs
