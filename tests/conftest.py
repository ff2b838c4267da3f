import os

import pytest
import torch


@pytest.fixture(autouse=True)
def _cohort_home(tmp_path, monkeypatch):
    """Every test gets its own cohort home, so nothing is written into the checkout."""
    monkeypatch.setenv("CDS_COHORTS", str(tmp_path / "cohorts"))
    os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(autouse=True)
def _one_thread():
    """Small nets run fastest (and most reproducibly) on one thread."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
