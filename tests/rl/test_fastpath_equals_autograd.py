"""The hand-derived gradient kernel (cds/rl/fastpath.py) against autograd on the same step."""

import numpy as np
import pytest
import torch

from cds.rl import fastpath
from cds.rl.config import PRESETS
from cds.rl.learner import Learner


def _batch(n=64, f=32, a=15, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, nxt = torch.randn(n, f, generator=g), torch.randn(n, f, generator=g)
    act = torch.randint(0, a, (n,), generator=g)
    rew = torch.randn(n, generator=g) * 0.3
    term = (torch.rand(n, generator=g) < 0.2).float()
    w = torch.rand(n, generator=g) + 0.5
    return obs, act, rew, nxt, term, w / w.max()


@pytest.mark.parametrize("algo,cql", [("hybrid", 0.0), ("hybrid", 1.0)])
def test_kernel_step_matches_autograd(algo, cql):
    cfg = PRESETS["default"].replace(algo=algo, cql_alpha=cql)
    fast, slow = Learner(cfg, 32, 15), Learner(cfg, 32, 15)
    assert fastpath.supports(fast.online) and fast._kernel is not None
    slow._kernel = slow._target_kernel = None  # force the autograd path
    slow.online.load_state_dict(fast.online.state_dict())
    slow.target.load_state_dict(fast.target.state_dict())
    batch = _batch()
    for _ in range(3):
        a = fast.update(*batch)
        b = slow.update(*batch)
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5, abs=1e-7)
        np.testing.assert_allclose(a["td_abs"], b["td_abs"], rtol=1e-4, atol=1e-6)
    for (name, p), q in zip(fast.online.named_parameters(), slow.online.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6, msg=name)
