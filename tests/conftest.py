import os

import pytest


@pytest.fixture(autouse=True)
def _cohort_home(tmp_path, monkeypatch):
    """Every test gets its own cohort home, so nothing is written into the checkout."""
    monkeypatch.setenv("CDS_COHORTS", str(tmp_path / "cohorts"))
    os.environ.setdefault("OMP_NUM_THREADS", "2")
