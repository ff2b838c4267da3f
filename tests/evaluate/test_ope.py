import numpy as np
import pytest

from cds.evaluate.ope import wis, wis_bootstrap


def test_wis_by_hand():
    # two one-step episodes: returns 1 and 0; weights 0.9/0.5 and 0.1/0.5
    est = wis([1, 2], [1.0, 0.0], pi_e=[0.9, 0.1], pi_b=[0.5, 0.5], gamma=1.0)
    assert est["wis"] == pytest.approx(0.9)
    w = np.array([1.8, 0.2])
    assert est["ess"] == pytest.approx(w.sum() ** 2 / (w**2).sum())


def test_wis_on_policy_is_the_mean_return_and_discounts():
    stay = [1, 1, 2, 2]
    reward = [0.0, 1.0, 0.0, -1.0]
    est = wis(stay, reward, pi_e=[0.5] * 4, pi_b=[0.5] * 4, gamma=0.9)
    assert est["wis"] == pytest.approx((0.9 - 0.9) / 2)
    assert est["behaviour_return"] == pytest.approx(0.0)
    boot = wis_bootstrap(stay, reward, [0.5] * 4, [0.5] * 4, gamma=0.9, n_boot=200)
    assert boot["ci"][0] <= boot["wis"] <= boot["ci"][1]
