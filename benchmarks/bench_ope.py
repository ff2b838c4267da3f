"""Off-policy evaluation against the simulator's truth on synth_8000.

    python benchmarks/bench_ope.py --run RUN [--repeats 5] [--fqe-steps 5000] [--n-boot 1000] [--check-steps 20000]

RUN is a finished `cds train --cohort synth_8000` run (default preset). For each policy
the script computes, on the run's test split, WIS, FQE and WDR with bootstrap 95% CIs
(cds.evaluate.ope.ope_estimates), and the truth: the mean discounted return (gamma 0.99)
of `repeats` counterfactual simulator rollouts per test patient from the same admissions
(seed 1). Policies: the run's hybrid (with its shield), a deterministic guideline version
of the simulated clinicians, a fixed random linear policy ("random-ish"), one constant
action ("standard care": antibiotics level 2, maintenance fluids) and d3rlpy's DoubleDQN
trained on the same training transitions (5000 steps). The logged clinicians themselves
(stochastic, history dependent) are the behaviour policy: their truth is compared with the
mean discounted return of the logged test episodes, which checks the estimand.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _results import update_section  # noqa: E402

GAMMA = 0.99


class FnPolicy:
    """A fn(clinical, scaled) -> actions policy acting in the vectorised simulator."""

    deterministic = True

    def __init__(self, fn, featurizer):
        from cds.cohort.catalog import VARIABLE_NAMES

        self.fn, self.featurizer = fn, featurizer
        self.cols = [VARIABLE_NAMES.index(f) for f in featurizer.features]

    def reset(self, view) -> None:
        pass

    def act(self, view, rng=None):
        clinical = view.obs_matrix()[:, self.cols]
        return np.asarray(self.fn(clinical, self.featurizer.scale(clinical)), dtype=np.int64), None


def guideline(features):
    """The simulated clinicians' rules (cds/simulator/policies.py) without their randomness and
    history: antibiotics started, standard level 2, 4 when severe, 3 in renal failure; fluids by
    MAP/lactate, none when hypoxaemic with MAP >= 70."""
    from cds.simulator.policies import FLUID_LEVELS

    ix = {f: i for i, f in enumerate(features)}

    def fn(clinical, scaled):
        v = {k: clinical[:, ix[k]] for k in ("Arterial_lactate", "MeanBP", "Creatinine", "PaO2_FiO2", "SpO2", "SOFA")}
        level = np.where((v["Arterial_lactate"] > 4.0) | (v["SOFA"] >= 11), 4, 2)
        level = np.where((v["Creatinine"] >= 3.5) & (level == 4), 3, level)
        fluid = np.where((v["MeanBP"] < 65) | (v["Arterial_lactate"] > 2.0), 2, 1)
        hypox = (v["PaO2_FiO2"] < 200) & (v["SpO2"] < 94)
        fluid = np.where(hypox & (fluid == 2) & (v["MeanBP"] >= 70), 1, fluid)
        fluid = np.where(hypox & (v["MeanBP"] >= 70), 0, fluid)
        return level * FLUID_LEVELS + fluid

    return fn


def discounted(rewards: np.ndarray) -> np.ndarray:
    return (rewards * GAMMA ** np.arange(rewards.shape[1])).sum(axis=1)


def ranking_line(truth: dict, est: dict) -> str:
    """Each estimator's ordering of the policies against the truth's, with Spearman's rho."""
    from scipy.stats import spearmanr

    names = list(est)
    order = lambda vals: " > ".join(sorted(names, key=lambda n: -vals[n]))  # noqa: E731
    parts = [f"truth: {order({n: truth[n][0] for n in names})}"]
    for k, label in (("wis", "WIS"), ("fqe", "FQE"), ("dr", "WDR")):
        rho = spearmanr([truth[n][0] for n in names], [est[n][k] for n in names]).statistic
        parts.append(f"{label} (Spearman {rho:+.2f}): {order({n: est[n][k] for n in names})}")
    return "- Rankings, best first. " + "; ".join(parts) + "."


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--fqe-steps", type=int, default=5000)
    ap.add_argument("--n-boot", type=int, default=1000)
    ap.add_argument("--d3rlpy-steps", type=int, default=5000)
    ap.add_argument("--check-steps", type=int, default=0, help="also refit FQE with this many steps ...")
    ap.add_argument("--check-policies", default="hybrid,standard care", help="... for these policies")
    args = ap.parse_args()

    from cds.cohort.store import load_cohort
    from cds.evaluate import d3rlpy_baselines as d3
    from cds.evaluate.ope import ope_estimates
    from cds.evaluate.survival import replay
    from cds.prepare import prepare
    from cds.runs import read_manifest
    from cds.simulator.admissions import admissions
    from cds.simulator.policies import ClinicianPolicy, FLUID_LEVELS
    from cds.runs import load_policy

    run = Path(args.run)
    manifest = read_manifest(run)
    cohort = load_cohort(manifest["cohort"]["name"])
    prep = prepare(cohort, seed=manifest["seed"])
    model, _ = load_policy(run)
    feat = prep.featurizer
    W = np.random.default_rng(0).normal(size=(feat.n_features, cohort.n_actions))
    t = time.perf_counter()
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as cds train and FQE do: several threads on a loaded 2-core machine crawl
    try:
        ddqn = d3.fit("doubledqn", prep.train, cohort.n_actions, steps=args.d3rlpy_steps, seed=42)
    finally:
        torch.set_num_threads(threads)
    d3_s = time.perf_counter() - t
    policies = {
        "hybrid": lambda c, z: model.decide(c, z).actions,
        "guideline": guideline(feat.features),
        "random-ish": lambda c, z: np.argmax(z @ W, axis=1),
        "standard care": lambda c, z: np.full(len(z), 2 * FLUID_LEVELS + 1),
        "d3rlpy DoubleDQN": lambda c, z: np.asarray(ddqn.predict(np.asarray(z, np.float32)), np.int64),
    }
    adm = admissions(cohort, prep.split.test)
    truth = {}
    for name, fn in policies.items():
        g = discounted(replay(FnPolicy(fn, feat), adm, repeats=args.repeats, seed=1).rewards)
        truth[name] = (float(g.mean()), float(g.std(ddof=1) / np.sqrt(len(g))))
    g = discounted(replay(ClinicianPolicy(), adm, repeats=args.repeats, seed=1).rewards)
    clin_truth = (float(g.mean()), float(g.std(ddof=1) / np.sqrt(len(g))))

    t = time.perf_counter()
    est = ope_estimates(prep, cohort, policies, n_boot=args.n_boot, fqe_steps=args.fqe_steps, seed=0)
    ope_s = time.perf_counter() - t
    behaviour_return = next(iter(est.values()))["behaviour_return"]

    rows = []
    for name, e in est.items():
        tv, se = truth[name]
        rows.append(f"| {name} | {tv:.3f} ± {se:.3f} | " + " | ".join(
            f"{e[k]:.3f} [{e[k + '_ci'][0]:.3f}, {e[k + '_ci'][1]:.3f}] ({e[k] - tv:+.3f})" for k in ("wis", "fqe", "dr"))
            + f" | {e['ess']:.1f} | {e['max_weight_share']:.2f} | {e['match_share']:.3f} | {e['step_match_share']:.2f} |")
    covered = {k: sum(e[k + "_ci"][0] <= truth[n][0] <= e[k + "_ci"][1] for n, e in est.items()) for k in ("wis", "fqe", "dr")}
    mae = {k: statistics.mean(abs(e[k] - truth[n][0]) for n, e in est.items()) for k in ("wis", "fqe", "dr")}
    fit_s = [e["fqe_fit_s"] for e in est.values()]
    check = ""
    if args.check_steps:
        names = args.check_policies.split(",")
        longer = ope_estimates(prep, cohort, {k: policies[k] for k in names}, n_boot=0, fqe_steps=args.check_steps)
        check = (f"\n- FQE with {args.check_steps} steps instead of {args.fqe_steps} (`--check-steps {args.check_steps}`): "
                 + "; ".join(f"{k} {e['fqe']:.3f} (error {e['fqe'] - truth[k][0]:+.3f}, was {est[k]['fqe'] - truth[k][0]:+.3f}), "
                             f"WDR {e['dr']:.3f} ({e['dr'] - truth[k][0]:+.3f})" for k, e in longer.items()) + ".")
    n_ep = next(iter(est.values()))["n_episodes"]
    flags = f" --check-steps {args.check_steps}" if args.check_steps else ""
    body = f"""`python benchmarks/bench_ope.py --run RUN --repeats {args.repeats} --fqe-steps {args.fqe_steps} --n-boot {args.n_boot}{flags}`
on `{run.name}` (`cds train --cohort synth_8000 --no-reports`, default preset). Estimand: expected discounted return
(gamma {GAMMA}) from the start of a test episode ({n_ep} test patients). Truth: mean discounted return of {args.repeats}
simulator rollouts per test patient from the same admissions (± standard error). Estimates with bootstrap 95% CIs
({args.n_boot} episode resamples, seed 0) and, in parentheses, estimate - truth. WIS/WDR soften each policy eps-greedy
(eps = 0.01); FQE: d3rlpy DiscreteFQE, {args.fqe_steps} steps, fitted on the training split. ESS, max weight share,
match share (episodes where the policy took the logged action at every step) and step match share describe the WIS weights.
With 18-block episodes a deterministic policy rarely follows a whole logged episode, so the trajectory weights collapse
onto a few episodes (see the ESS): WIS and WDR rest on those few. The FQE interval holds the fitted Q fixed
(docs/metrics.md, 4.1), so it shows the spread of the test patients, not the error of the fit.

| policy | truth | WIS (error) | FQE (error) | WDR (error) | ESS | max w share | match share | step match |
|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

- Mean absolute error over the {len(est)} policies: WIS {mae['wis']:.3f}, FQE {mae['fqe']:.3f}, WDR {mae['dr']:.3f};
  CIs covering the truth: WIS {covered['wis']}/{len(est)}, FQE {covered['fqe']}/{len(est)}, WDR {covered['dr']}/{len(est)}.
{ranking_line(truth, est)}
- Estimand check: the logged clinicians' mean discounted test return is {behaviour_return:.3f}; their simulator truth
  from the same admissions is {clin_truth[0]:.3f} ± {clin_truth[1]:.3f}.
- Cost: ope_estimates took {ope_s:.0f} s for {len(est)} policies (FQE fit + Q, median {statistics.median(fit_s):.1f} s per
  policy; the rest is WIS/WDR bootstraps); DoubleDQN training {d3_s:.0f} s. The 2-core machine was shared with other jobs.{check}
"""
    print(body)
    print(json.dumps({"truth": truth, "estimates": est}, indent=1, default=float))
    update_section("ope", "Off-policy evaluation against the simulator's truth", body)


if __name__ == "__main__":
    main()
