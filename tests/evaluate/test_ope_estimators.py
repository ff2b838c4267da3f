"""WIS, ESS and doubly robust against values worked out by hand on tiny MDPs (linear FQE: test_ope_calibrated.py)."""

import numpy as np
import pytest

from cds.evaluate.ope import doubly_robust, weight_diagnostics, wis, wis_bootstrap

# A two-step MDP: s0 -> s1 -> end whatever the action; r = 1 for action 0, 0 for action 1.
# pi_e(0) = 0.9, pi_e(1) = 0.1 in both states; behaviour uniform (0.5); gamma = 0.5.
# V(s1) = 0.9, Q(s0, a) = r(a) + 0.5 * 0.9, V(s0) = 0.9 + 0.45 = 1.35.
PE = {0: 0.9, 1: 0.1}
GAMMA = 0.5
V0 = 1.35


def _episodes(seqs):
    stay, reward, pi_e, pi_b, t = [], [], [], [], []
    for i, seq in enumerate(seqs):
        for k, a in enumerate(seq):
            stay.append(i + 1)
            reward.append(1.0 if a == 0 else 0.0)
            pi_e.append(PE[a])
            pi_b.append(0.5)
            t.append(k)
    return np.array(stay), np.array(reward), np.array(pi_e), np.array(pi_b), np.array(t)


def test_wis_two_state_mdp_by_hand():
    # all four action sequences once: weights 3.24, 0.36, 0.36, 0.04; returns 1.5, 1, 0.5, 0
    stay, r, pe, pb, _ = _episodes([(0, 0), (0, 1), (1, 0), (1, 1)])
    est = wis(stay, r, pe, pb, gamma=GAMMA)
    assert est["wis"] == pytest.approx((3.24 * 1.5 + 0.36 * 1 + 0.36 * 0.5) / 4.0)
    assert est["wis"] == pytest.approx(V0)  # every sequence once: WIS recovers the true value
    assert est["ess"] == pytest.approx(16.0 / (3.24**2 + 2 * 0.36**2 + 0.04**2))
    assert est["max_weight_share"] == pytest.approx(3.24 / 4.0)


def test_weight_diagnostics_by_hand():
    logw = np.log([4.0, 2.0, 1.0, 1.0])
    d = weight_diagnostics(logw, matched=np.array([True, False, False, False]))
    assert d["ess"] == pytest.approx(64.0 / 22.0)
    assert d["ess_share"] == pytest.approx(64.0 / 22.0 / 4)
    assert d["max_weight_share"] == pytest.approx(0.5)
    assert d["top10_weight_share"] == pytest.approx(1.0)
    assert d["match_share"] == pytest.approx(0.25)
    # scale-free: multiplying every weight by a constant changes nothing
    assert weight_diagnostics(logw + 300.0)["ess"] == pytest.approx(d["ess"])


# Episodes A = (0, 0), B = (0, 1), C = (1,) (one step). rho_0: 1.8, 1.8, 0.2; rho_01: 3.24, 0.36, (0.2).
UNBALANCED = [(0, 0), (0, 1), (1,)]
PDIS = (1.8 + 1.8) / 3 + GAMMA * 3.24 / 3  # 1.74
PDWIS = (1.8 + 1.8) / 3.8 + GAMMA * 3.24 / 3.8  # C keeps rho = 0.2 after it ends


def test_dr_with_a_zero_model_is_per_decision_is():
    stay, r, pe, pb, _ = _episodes(UNBALANCED)
    zero = np.zeros(len(r))
    assert PDIS == pytest.approx(1.74)
    assert doubly_robust(stay, r, pe, pb, zero, zero, gamma=GAMMA, weighted=False)["dr"] == pytest.approx(PDIS)
    assert doubly_robust(stay, r, pe, pb, zero, zero, gamma=GAMMA, weighted=True)["dr"] == pytest.approx(PDWIS)


def _exact_q(a, t):
    q = np.where(a == 0, 1.0, 0.0)
    return np.where(t == 0, q + GAMMA * 0.9, q)


def test_dr_with_the_exact_model_has_zero_variance():
    rng = np.random.default_rng(3)
    seqs = [tuple(rng.integers(0, 2, 2)) for _ in range(40)]
    stay, r, pe, pb, t = _episodes(seqs)
    q = _exact_q(np.array([a for s in seqs for a in s]), t)
    v = np.where(t == 0, V0, 0.9)  # sum_a pi_e(a|s) Q(s, a)
    for weighted in (False, True):
        out = doubly_robust(stay, r, pe, pb, q, v, gamma=GAMMA, weighted=weighted, n_boot=200, seed=1)
        assert out["dr"] == pytest.approx(V0)
        assert out["ci"] == pytest.approx([V0, V0])  # every resample gives the true value
    # while WIS on the same episodes is off and its interval is wide
    boot = wis_bootstrap(stay, r, pe, pb, gamma=GAMMA, n_boot=200, seed=1)
    assert boot["ci"][1] - boot["ci"][0] > 0.1


def test_bootstrap_ci_contains_estimate_and_is_deterministic():
    rng = np.random.default_rng(0)
    seqs = [tuple(rng.integers(0, 2, rng.integers(1, 4))) for _ in range(60)]
    stay, r, pe, pb, t = _episodes(seqs)
    a = np.array([x for s in seqs for x in s])
    q, v = 0.8 * _exact_q(a, t), np.full(len(a), 0.5)  # an imperfect model
    d1 = doubly_robust(stay, r, pe, pb, q, v, gamma=GAMMA, n_boot=300, seed=7)
    d2 = doubly_robust(stay, r, pe, pb, q, v, gamma=GAMMA, n_boot=300, seed=7)
    d3 = doubly_robust(stay, r, pe, pb, q, v, gamma=GAMMA, n_boot=300, seed=8)
    assert d1 == d2 and d1["ci"] != d3["ci"]
    assert d1["ci"][0] <= d1["dr"] <= d1["ci"][1]
    w1 = wis_bootstrap(stay, r, pe, pb, gamma=GAMMA, n_boot=300, seed=7)
    assert w1 == wis_bootstrap(stay, r, pe, pb, gamma=GAMMA, n_boot=300, seed=7)
    assert w1["ci"][0] <= w1["wis"] <= w1["ci"][1]


@pytest.mark.slow
def test_ope_estimates_on_a_small_cohort():
    from cds.evaluate.ope import EPS, ESTIMATORS, INSUFFICIENT, Mixture, ope_estimates
    from cds.prepare import prepare
    from cds.train import ensure_cohort

    cohort = ensure_cohort("synth_200")
    prep = prepare(cohort, seed=0)
    W = np.random.default_rng(0).normal(size=(prep.featurizer.n_features, cohort.n_actions))
    policies = {"constant": lambda c, z: np.full(len(z), 7), "linear": lambda c, z: np.argmax(z @ W, axis=1),
                "clinicians": Mixture(None, 1.0)}
    est = ope_estimates(prep, cohort, policies, n_boot=100, fqe_boot=10, seed=3, ess_min=5.0)
    tr = prep.test
    n = len(np.unique(tr.stay_id))
    G = []
    for s in np.unique(tr.stay_id):
        r = tr.reward[tr.stay_id == s][np.argsort(tr.step[tr.stay_id == s])]
        G.append(sum(0.99**k * float(x) for k, x in enumerate(r)))
    G = np.array(G)
    for name, e in est.items():
        assert e["n_episodes"] == n and e["eps"] == EPS
        for k in ESTIMATORS:
            lo, hi = e[k + "_ci_raw"]
            assert lo <= hi and np.isfinite(e["raw"][k]), (name, k)
        assert 1.0 <= e["ess"] <= n and 0 < e["max_weight_share"] <= 1
        assert e["behaviour_return"] == pytest.approx(G.mean())
        for k in ("wis", "pdwis", "wis_clipped", "dr"):  # a refused IS estimate is the text, with no interval
            if e["ess"] < 5.0:
                assert e[k] == INSUFFICIENT.format(ess=e["ess"], threshold=5.0) and e[k + "_ci"] is None
            else:
                assert e[k] == e["raw"][k]
    # the behaviour policy itself: weights 1, every IS estimate is the mean logged return
    clin = est["clinicians"]
    assert clin["ess"] == pytest.approx(n)
    for k in ("wis", "pdwis", "wis_clipped", "dr"):
        assert clin[k] == pytest.approx(G.mean())
    # support: the behaviour part counts as matched; below SUPPORT_MIN the default (FQE) is withheld
    from cds.evaluate import fqe_bias
    from cds.evaluate.ope import BIAS_KAPPA, SUPPORT_MIN, UNSUPPORTED, digits_below

    assert clin["support"] == 1.0 and clin["default"]["value"] == clin["fqe"]
    for e in est.values():
        d, b = e["default"], e["fqe_bias"]
        if e["support"] < SUPPORT_MIN:
            assert d["value"] == UNSUPPORTED.format(support=digits_below(e["support"], SUPPORT_MIN),
                                                    threshold=SUPPORT_MIN)
            assert isinstance(e["fqe"], float)
        else:
            assert d["value"] == e["fqe"]
        # every policy, withheld or not, gets the refit interval widened by the bias allowance
        low, high = e["return_range"]
        assert d["ci_fit"] == e["fqe_ci"] and d["raw"] == e["fqe"]
        assert d["ci"] == fqe_bias.widen(e["fqe_ci"], b, kappa=BIAS_KAPPA, low=low, high=high)
        assert d["ci"][0] <= min(e["fqe_ci"][0], d["lower_bound"]) and d["ci"][1] >= e["fqe_ci"][1]
        assert d["bias_half_width"] == pytest.approx(BIAS_KAPPA * (abs(b["bias"]) + 1.959964 * b["se"])
                                                     + b["worst_part"])
        assert sum(b["occupancy"]) == pytest.approx(np.mean([np.sum(0.99 ** np.arange((tr.stay_id == s).sum()))
                                                            for s in np.unique(tr.stay_id)]))
    # every policy carries its rank under the default rule (cds.evaluate.ranking)
    from cds.evaluate.ranking import RANKING, policy_ranks

    assert {n: e["default"]["rank"] for n, e in est.items()} == policy_ranks(est, SUPPORT_MIN)
    assert sorted(e["default"]["rank"] for e in est.values()) == [1, 2, 3]
    assert all(e["default"]["ranking"] == RANKING for e in est.values())
    const = est["constant"]
    assert const["support"] == pytest.approx(const["step_match_share"])
    # the share of episodes the constant policy matches at every step, counted directly
    match = [np.all(tr.action[tr.stay_id == s] == 7) for s in np.unique(tr.stay_id)]
    assert const["match_share"] == pytest.approx(np.mean(match))
    assert const["step_match_share"] == pytest.approx(np.mean(tr.action == 7))
    again = ope_estimates(prep, cohort, {"constant": policies["constant"]}, n_boot=100, fqe_boot=10, seed=3,
                          ess_min=5.0)
    assert again["constant"]["raw"] == const["raw"]
    assert again["constant"]["fqe_ci"] == const["fqe_ci"]


def test_support_is_printed_visibly_below_the_threshold():
    from cds.evaluate.ope import UNSUPPORTED, digits_below

    assert digits_below(0.05, 0.1) == "0.05" and digits_below(0.0996, 0.1) == "0.0996"
    assert digits_below(0.0999999, 0.1) == "0.0999999" and digits_below(0.0, 0.1) == "0.00"
    assert UNSUPPORTED.format(support=digits_below(0.0996, 0.1), threshold=0.1) == "insufficient support (0.0996 < 0.1)"
    from cds.evaluate.ope import SUPPORT_MIN, support_text

    assert SUPPORT_MIN == 0.1 and support_text(0.0967) == "0.097" and support_text(0.161) == "0.16"
