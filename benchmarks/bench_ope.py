"""Calibration of off-policy evaluation against the simulator's truth on synth_8000.

    python benchmarks/bench_ope.py --run RUN [--repeats 5] [--n-boot 1000] [--fqe-boot 100]
                                   [--ddqn-steps 3000] [--ddqn-cache DIR]
    python benchmarks/bench_ope.py imported [--stays 8000] [--steps 2000]

RUN is a finished `cds train --cohort synth_8000` run (default preset, a hybrid). On the run's
test split, every estimator of cds.evaluate.ope.ope_estimates (WIS, clipped WIS, per-decision
WIS, FQE, WDR) is computed for 12 policies of graded quality and distance from the logged data,
and compared with the truth: the mean discounted return (gamma 0.99) of `repeats` simulator
rollouts per test patient from the same admissions (seed 1). Policies: the clinicians (the
behaviour policy), mixtures of clinician and hybrid (25/50/75 % hybrid) and of clinician and
guideline (50 %), the hybrid, behaviour cloning (the greedy action of the logistic-regression
behaviour model), the hybrid's Q-network without its constraint and shield, our DDQN trained
on the same transitions (`--ddqn-steps`, cached), the guideline (the clinicians' rules without
their randomness), a constant "standard care" action and a fixed random linear policy. The
table gives, per estimator, the error, whether the 95 % CI covers the truth, and the Spearman
correlation of its ranking with the truth's: the evidence for the default estimator.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _results import CpuMeter, update_section  # noqa: E402

GAMMA = 0.99
ESTIMATORS = (("wis", "WIS"), ("wis_clipped", "clipped WIS"), ("pdwis", "PDWIS"), ("fqe", "FQE"), ("dr", "WDR"))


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


class MixPolicy:
    """At every step, each patient's action is the clinician's with probability ``beta``, else fn's.
    The clinician sees every step (its history evolves as when it acts alone)."""

    deterministic = False

    def __init__(self, fn, featurizer, beta: float):
        from cds.simulator.policies import ClinicianPolicy

        self.clin, self.det, self.beta = ClinicianPolicy(), FnPolicy(fn, featurizer), beta

    def reset(self, view) -> None:
        self.clin.reset(view)

    def act(self, view, rng):
        a_c, _ = self.clin.act(view, rng)
        a_f, _ = self.det.act(view)
        return np.where(rng.random(view.n) < self.beta, a_c, a_f), None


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


def ddqn_learner(prep, n_actions: int, steps: int, cache: Path):
    """Our DDQN (no constraint, no shield) on the training transitions; cached as safetensors."""
    from cds.rl.config import preset
    from cds.rl import load_model, save_model, train_offline

    if (cache / "model.safetensors").is_file():
        return load_model(cache / "model.safetensors").learner, 0.0
    import torch

    torch.set_num_threads(1)
    t = time.perf_counter()
    learner, _ = train_offline(prep.train, preset("default", "ddqn", max_steps=steps, steps_per_epoch=500, seed=42),
                               val=prep.val, n_actions=n_actions)
    cache.mkdir(parents=True, exist_ok=True)
    save_model(cache, learner, {"baseline": "ddqn"})
    return load_model(cache / "model.safetensors").learner, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--n-boot", type=int, default=1000)
    ap.add_argument("--fqe-boot", type=int, default=100)
    ap.add_argument("--ddqn-steps", type=int, default=3000)
    ap.add_argument("--ddqn-cache", default="/tmp/cds_bench_ope_ddqn")
    ap.add_argument("--cohort", help="the run's cohort folder, when its manifest path is relative to elsewhere")
    ap.add_argument("--no-write", action="store_true", help="print only; leave RESULTS.md alone")
    args = ap.parse_args()

    import torch
    from scipy.stats import spearmanr
    from sklearn.linear_model import LogisticRegression

    from cds.cohort.store import load_cohort
    from cds.evaluate.ope import DEFAULT_ESTIMATOR, Mixture, ope_estimates
    from cds.evaluate.survival import replay
    from cds.policy import ModelPolicy
    from cds.prepare import prepare
    from cds.runs import read_manifest
    from cds.simulator.admissions import admissions
    from cds.simulator.policies import FLUID_LEVELS, ClinicianPolicy
    from cds.runs import load_policy

    torch.set_num_threads(1)
    run = Path(args.run)
    manifest = read_manifest(run)
    cohort = load_cohort(args.cohort or manifest["cohort"].get("path") or manifest["cohort"]["name"])
    prep = prepare(cohort, seed=int(manifest["seed"]))
    model, _ = load_policy(run)
    feat, A = prep.featurizer, cohort.n_actions
    W = np.random.default_rng(0).normal(size=(feat.n_features, A))
    bc = LogisticRegression(max_iter=300).fit(prep.train.obs, prep.train.action)
    unconstrained = model.learner
    ddqn, ddqn_s = ddqn_learner(prep, A, args.ddqn_steps, Path(args.ddqn_cache) / f"steps{args.ddqn_steps}")
    ddqn_pol = ModelPolicy(ddqn, feat, shield=False)
    hybrid = lambda c, z: model.decide(c, z).actions  # noqa: E731
    guide = guideline(feat.features)
    det = {
        "hybrid": hybrid,
        "BC (greedy behaviour model)": lambda c, z: bc.classes_[bc.predict_proba(z).argmax(axis=1)],
        "hybrid Q, no constraint or shield": lambda c, z: unconstrained.q_values(z).argmax(axis=1),
        f"DDQN ({args.ddqn_steps} steps)": lambda c, z: ddqn_pol.decide(c, z).actions,
        "guideline": guide,
        "standard care": lambda c, z: np.full(len(z), 2 * FLUID_LEVELS + 1),
        "random-ish": lambda c, z: np.argmax(z @ W, axis=1),
    }
    policies = {"clinicians": Mixture(None, 1.0)}
    for share in (0.25, 0.5, 0.75):
        policies[f"{round(share * 100)} % hybrid, rest clinician"] = Mixture(hybrid, 1.0 - share)
    policies["50 % guideline, rest clinician"] = Mixture(guide, 0.5)
    policies.update(det)

    adm = admissions(cohort, prep.split.test)
    truth = {}
    t = time.perf_counter()
    for name, pol in policies.items():
        if name == "clinicians":
            sim = ClinicianPolicy()
        elif isinstance(pol, Mixture):
            sim = MixPolicy(pol.fn, feat, pol.behaviour_weight)
        else:
            sim = FnPolicy(pol, feat)
        g = discounted(replay(sim, adm, repeats=args.repeats, seed=1).rewards)
        truth[name] = (float(g.mean()), float(g.std(ddof=1) / np.sqrt(len(g))))
    truth_s = time.perf_counter() - t

    with CpuMeter() as meter:
        est = ope_estimates(prep, cohort, policies, n_boot=args.n_boot, fqe_boot=args.fqe_boot, seed=0)
    names = list(est)
    tv = {n: truth[n][0] for n in names}

    def cell(e, k, n):
        v, ci = e["raw"][k], e[k + "_ci_raw"]
        cov = "✓" if ci and ci[0] <= tv[n] <= ci[1] else "✗"
        refused = " †" if isinstance(e[k], str) else ""
        return f"{v:.3f} ({v - tv[n]:+.3f}) [{ci[0]:.2f}, {ci[1]:.2f}] {cov}{refused}"

    rows = [f"| {n} | {truth[n][0]:.3f} ± {truth[n][1]:.3f} | " + " | ".join(cell(e, k, n) for k, _ in ESTIMATORS)
            + f" | {e['ess']:.1f} | {e['max_weight_share']:.2f} | {e['step_match_share']:.2f} | {e['support']:.2f} |"
            for n, e in est.items()]
    summary = {}
    for k, label in ESTIMATORS:
        errs = [est[n]["raw"][k] - tv[n] for n in names]
        cov = sum(est[n][k + "_ci_raw"][0] <= tv[n] <= est[n][k + "_ci_raw"][1] for n in names)
        rho = float(spearmanr([tv[n] for n in names], [est[n]["raw"][k] for n in names]).statistic)
        kept = [n for n in names if not isinstance(est[n][k], str)]
        summary[k] = {"mae": statistics.mean(abs(x) for x in errs), "coverage": cov, "spearman": rho,
                      "reported": len(kept),
                      "mae_reported": statistics.mean(abs(est[n]["raw"][k] - tv[n]) for n in kept) if kept else None,
                      "coverage_reported": sum(est[n][k + "_ci_raw"][0] <= tv[n] <= est[n][k + "_ci_raw"][1] for n in kept)}
    lines = [f"| {label} | {summary[k]['mae']:.3f} | {summary[k]['coverage']}/{len(names)} | {summary[k]['spearman']:+.2f} | "
             f"{summary[k]['reported']}/{len(names)} | "
             + (f"{summary[k]['mae_reported']:.3f} | {summary[k]['coverage_reported']}/{summary[k]['reported']}" if summary[k]['reported'] else "— | —")
             + " |" for k, label in ESTIMATORS]
    dk = DEFAULT_ESTIMATOR
    kept = [n for n in names if not isinstance(est[n]["default"]["value"], str)]
    kept_cov = sum(est[n][dk + "_ci_raw"][0] <= tv[n] <= est[n][dk + "_ci_raw"][1] for n in kept)
    kept_mae = statistics.mean(abs(est[n]["raw"][dk] - tv[n]) for n in kept) if kept else float("nan")
    kept_rho = (float(spearmanr([tv[n] for n in kept], [est[n]["raw"][dk] for n in kept]).statistic)
                if len(kept) > 2 else float("nan"))
    withheld = [n for n in names if n not in kept]
    lb = [(n, est[n]["default"]["lower_bound"], est[n]["hcope_lower_bound"]) for n in names]
    lb_ok = sum(b is not None and b <= tv[n] for n, b, _ in lb)
    hc_ok = sum(h <= tv[n] for n, _, h in lb)
    n_ep = est[names[0]]["n_episodes"]
    steal = "n/a" if meter.steal is None else f"{100 * meter.steal:.0f} %"
    body = f"""`python benchmarks/bench_ope.py --run RUN --repeats {args.repeats} --n-boot {args.n_boot} --fqe-boot {args.fqe_boot} --ddqn-steps {args.ddqn_steps}`
on `{run.name}` (`cds train --cohort synth_8000`, default preset). Estimand: expected discounted return (gamma {GAMMA})
from the start of a test episode ({n_ep} test patients). Truth: mean discounted return of {args.repeats} simulator rollouts
per test patient from the same admissions (± standard error). Each cell: estimate (estimate − truth) [95 % CI] and
whether the CI covers the truth; † marks an importance-sampling estimate that `cds evaluate` refuses to report
(ESS < {est[names[0]]["ess_min"]:g}: "insufficient overlap"). WIS, clipped WIS (trajectory weights truncated at sqrt(n) times their mean)
and PDWIS resample the test patients ({args.n_boot} resamples). FQE is linear LSTD-Q on precomputed target actions, fitted on the
training split and refitted on {args.fqe_boot} resamples of its patients, each paired with a resample of the test patients; WDR
uses those refitted Q. ESS and max weight share: trajectory weights; step match: share of test steps where the policy's
action is the logged one. Mixtures are evaluated with the logged behaviour probability for their clinician part.

| policy | truth | {' | '.join(label for _, label in ESTIMATORS)} | ESS | max w share | step match | support |
|---|---|{'---|' * len(ESTIMATORS)}---|---|---|---|
{chr(10).join(rows)}

Per estimator over the {len(names)} policies (all of them, refused or not; then only those it would report):

| estimator | MAE | CI covers truth | Spearman | reported | MAE (reported) | CI covers (reported) |
|---|---|---|---|---|---|---|
{chr(10).join(lines)}

- Default estimator of `cds evaluate`: **{DEFAULT_ESTIMATOR.upper()}** (chosen from this table: the smallest error of the
  estimators that give every policy a number). As `cds evaluate` reports it, it is withheld when the policy's support
  (the share of steps where the logged action is the policy's, counting a mixture's clinician part as matched) is
  below 0.1: withheld for {len(withheld)} ({', '.join(withheld) or 'none'}); over the {len(kept)} others, MAE {kept_mae:.3f},
  CIs cover the truth for {kept_cov}/{len(kept)}, Spearman {kept_rho:+.2f}.
- The FQE shrinkage (action-specific penalty 0.7 n/|A|, docs/metrics.md §4.1) and the support threshold were chosen
  on this benchmark; no second synthetic cohort confirms them.
- The default's one-sided 95 % bootstrap lower bound (5th percentile of the refits) lies below the truth for {lb_ok}/{len(names)} policies
  (withheld ones not counted as below); the high-confidence bound
  (empirical Bernstein on clipped trajectory IS, clip 10) for {hc_ok}/{len(names)}, and is informative only near the data
  (clinicians: {dict((n, h) for n, _, h in lb)['clinicians']:.3f} vs truth {tv['clinicians']:.3f}).
- Cost: ope_estimates took {meter.wall:.0f} s wall, {meter.cpu:.0f} s CPU for {len(names)} policies (hypervisor steal {steal}), on
  the shared 2-core machine; the simulator truth {truth_s:.0f} s; DDQN training {ddqn_s:.0f} s (0 = cached).
"""
    print(body)
    print(json.dumps({"truth": truth, "summary": summary}, indent=1, default=float))
    if not args.no_write:
        update_section("ope", "Off-policy evaluation against the simulator's truth", body)




def mimic_table(n_stays: int, seed: int = 0):
    """An AI-Clinician MIMICtable: 3-6 blocs per stay, doses that depend on the vitals, 90-day
    mortality that depends on the first heart rate and the fluids (as tests/evaluate/test_evaluate_offpolicy.py)."""
    import pandas as pd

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
                         "gender": i % 2, "age": float(rng.uniform(30, 85) * 365.25), "HR": hr0 + rng.normal(0, 5) - 3 * b,
                         "SysBP": mbp + 35, "MeanBP": mbp, "DiaBP": mbp - 15, "RR": rng.normal(18, 3),
                         "SpO2": float(np.clip(rng.normal(96, 2), 80, 100)), "Temp_C": rng.normal(37.4, 0.5),
                         "GCS": 15.0, "Creatinine": rng.uniform(0.6, 2.5), "input_4hourly": fluid,
                         "max_dose_vaso": vaso})
        died = int(rng.random() < 1 / (1 + np.exp(-(hr0 - 100) / 10 + np.mean(fluids) / 40)))
        for r in rows[-n:]:
            r["mortality_90d"] = died
    return pd.DataFrame(rows)


def imported_main(argv) -> None:
    """`python benchmarks/bench_ope.py imported --stays 8000 --steps 2000`: `cds evaluate` on an
    AI-Clinician cohort (no simulator), timed."""
    import subprocess
    import tempfile

    ap = argparse.ArgumentParser()
    ap.add_argument("--stays", type=int, default=8000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="cds_bench_ope_imported_") as tmp:
        home = Path(tmp)
        env = {**os.environ, "CDS_COHORTS": str(home / "cohorts")}
        data = home / "MIMICtable.csv"
        mimic_table(args.stays).to_csv(data, index=False)

        def cds(*a):
            t = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "cds.cli", *a], env=env, capture_output=True, text=True,
                               check=True)
            return r.stdout, time.perf_counter() - t

        cds("cohort", "import", str(data), "--name", "aic", "--format", "aiclinician")
        out, train_s = cds("train", "--cohort", "aic", "--steps", str(args.steps), "--no-reports",
                           "--out", str(home / "runs"))
        run = out.strip().splitlines()[-1][len("run: "):]
        with CpuMeter() as meter:
            out, eval_s = cds("evaluate", "--run", run, "--json")
    ev = json.loads(out[out.index("{"):out.rindex("}") + 1])
    cal = ev["behaviour"]["calibration"]
    steal = "n/a" if meter.steal is None else f"{100 * meter.steal:.0f} %"
    rows = []
    for n, e in ev["ope"].items():
        d = e["default"]
        ci = d["ci"]
        val = d["value"] if isinstance(d["value"], str) else f"{d['value']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"
        wis = e["wis"] if isinstance(e["wis"], str) else f"{e['wis']:.3f}"
        rows.append(f"| {n} | {val} | {wis} | {e['ess']:.1f} | {e['step_match_share']:.2f} |")
    body = f"""`python benchmarks/bench_ope.py imported --stays {args.stays} --steps {args.steps}`: an AI-Clinician MIMICtable of
{args.stays} stays generated by the script (25 dose actions, no behaviour probabilities, reward ±1 at the end of the stay),
`cds cohort import --format aiclinician`, `cds train --steps {args.steps} --no-reports` ({train_s:.0f} s), then
`cds evaluate --run RUN --json`, which trains ddqn and ddqn with the constraint at three thresholds with the same
step budget, selects the threshold and the stopping point (half or all of the budget) by FQE on the validation split
and estimates every policy on the test split
({ev['scope']['test_patients']} patients).

| policy | FQE (default) [95 % CI] | WIS | ESS | step match |
|---|---|---|---|---|
{chr(10).join(rows)}

- `cds evaluate` took {eval_s:.0f} s wall ({meter.cpu:.0f} s CPU of its child processes and itself; hypervisor steal {steal}) on the shared
  2-core machine: baselines {ev['timings']['baselines_s']:.0f} s, OPE {ev['timings']['ope_s']:.0f} s. Exit code 0.
- Selection on validation: threshold@steps {ev['selection']['chosen']} (FQE on the validation split:
  {', '.join(f"{k}: {v:.3f}" for k, v in ev['selection']['scores'].items())}).
- Behaviour model calibration (validation split): log loss {cal['log_loss']:.3f}, Brier {cal['brier']:.3f}, class-wise ECE {cal['ece']:.4f}.
"""
    print(body)
    if not args.no_write:
        update_section("ope-imported", "`cds evaluate` on an imported cohort (no simulator)", body)


if __name__ == "__main__":
    if sys.argv[1:2] == ["imported"]:
        imported_main(sys.argv[2:])
    else:
        main()
