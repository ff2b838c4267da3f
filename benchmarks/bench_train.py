"""Training figures: throughput against d3rlpy, policy quality on synth_8000, end to end time.

    python benchmarks/bench_train.py throughput [--steps 3000] [--repeats 3]
    python benchmarks/bench_train.py quality [--steps N] [--repeats 5]
    python benchmarks/bench_train.py e2e

throughput: gradient steps/s of the default hybrid (and ddqn, and the paper preset) and
of d3rlpy's DoubleDQN at batch 64 on the same synth_8000 training transitions, measured
in one process; the first 10 % of steps are warm-up and not timed; medians over repeats.
quality: every learner trained with the same step budget on the same transitions, then
replayed from the same synth_8000 test patients (`repeats` rollouts each) in the simulator.
e2e: wall time of `cds train --cohort synth_8000` (default preset) in a fresh folder.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _results import update_section  # noqa: E402


def _data():
    from cds.cohort.generate import generate_cohort
    from cds.cohort.store import load_cohort
    from cds.prepare import prepare

    home = Path(tempfile.mkdtemp())
    cohort = load_cohort(generate_cohort("synth_8000", home=home))
    return cohort, prepare(cohort, seed=42)


def ours_steps_per_s(prep, preset: str, algo: str, steps: int) -> float:
    from cds.rl.config import preset as make_preset
    from cds.rl.loop import train_offline

    stamps = []
    cfg = make_preset(preset, algo, max_steps=steps, steps_per_epoch=steps, early_stop_patience=0,
                      eval_max_transitions=1)

    def cb(step, total, info):
        stamps.append((step, time.perf_counter()))

    warm = max(1, steps // 10)
    train_offline(prep.train, cfg, n_actions=15, progress=cb, progress_every=warm)
    (s0, t0), (s1, t1) = stamps[0], stamps[-2] if len(stamps) > 2 else stamps[-1]
    return (s1 - s0) / (t1 - t0)


def d3rlpy_steps_per_s(prep, steps: int) -> float:
    from cds.evaluate.d3rlpy_baselines import fit

    stamps = []
    warm = max(1, steps // 10)
    fit("doubledqn", prep.train, 15, steps=steps, batch_size=64,
        callback=lambda algo, epoch, step: stamps.append((step, time.perf_counter())) if step % warm == 0 else None)
    (s0, t0), (s1, t1) = stamps[0], stamps[-1]
    return (s1 - s0) / (t1 - t0)


def throughput(args) -> None:
    import torch

    torch.set_num_threads(1)
    _, prep = _data()
    res = {"hybrid (default)": [], "ddqn (default)": [], "d3rlpy DoubleDQN": [], "hybrid (paper)": []}
    for _ in range(args.repeats):
        res["hybrid (default)"].append(ours_steps_per_s(prep, "default", "hybrid", args.steps))
        res["d3rlpy DoubleDQN"].append(d3rlpy_steps_per_s(prep, args.steps))
        res["ddqn (default)"].append(ours_steps_per_s(prep, "default", "ddqn", args.steps))
    res["hybrid (paper)"].append(ours_steps_per_s(prep, "paper", "hybrid", max(200, args.steps // 10)))
    med = {k: statistics.median(v) for k, v in res.items()}
    peer = med["d3rlpy DoubleDQN"]
    lines = ["| learner | steps/s (median) | runs | ratio to d3rlpy DoubleDQN |", "|---|---:|---:|---:|"]
    for k, v in med.items():
        lines.append(f"| {k} | {v:.0f} | {len(res[k])} | {v / peer:.2f} |")
    goal = "met" if med["hybrid (default)"] >= peer else "NOT met"
    body = (f"`python benchmarks/bench_train.py throughput --steps {args.steps} --repeats {args.repeats}` "
            f"(batch 64, 32 features, 15 actions, {len(prep.train):,} synth_8000 training transitions, "
            "torch.set_num_threads(1) for every learner, including d3rlpy)\n\n" + "\n".join(lines)
            + f"\n\nGoal: default hybrid / d3rlpy DoubleDQN >= 1.0 — **{goal}** "
              f"({med['hybrid (default)'] / peer:.2f}).")
    print(body)
    update_section("train-throughput", "Training throughput vs d3rlpy", body)


def quality(args) -> None:
    import torch

    torch.set_num_threads(1)
    from cds.evaluate.d3rlpy_baselines import D3rlpyPolicy, fit
    from cds.evaluate.survival import replay, rollout_summary
    from cds.policy import ModelPolicy, SimulatorPolicy
    from cds.rl.config import PRESETS, preset
    from cds.rl.loop import train_offline
    from cds.simulator.admissions import admissions
    from cds.simulator.policies import ClinicianPolicy, OraclePolicy

    cohort, prep = _data()
    adm = admissions(cohort, prep.split.test)
    steps = args.steps or PRESETS["default"].max_steps
    pols, train_s = {}, {}
    for algo in ("hybrid", "ddqn", "dqn"):
        t = time.perf_counter()
        cfg = preset("default", algo, max_steps=steps)
        learner, _ = train_offline(prep.train, cfg, val=prep.val, n_actions=15)
        train_s[algo] = time.perf_counter() - t
        pols[algo] = SimulatorPolicy(ModelPolicy(learner, prep.featurizer, shield=algo == "hybrid"))
        if algo == "hybrid":
            pols["hybrid (no shield)"] = SimulatorPolicy(ModelPolicy(learner, prep.featurizer, shield=False))
    variants = (("hybrid without the BCQ constraint", {"bcq_threshold": None}),
                ("hybrid without BCQ, with CQL (alpha 1)", {"bcq_threshold": None, "cql_alpha": 1.0}))
    for extra, kw in variants:
        if args.variants:
            t = time.perf_counter()
            learner, _ = train_offline(prep.train, preset("default", "hybrid", max_steps=steps, **kw), n_actions=15)
            train_s[extra] = time.perf_counter() - t
            pols[extra] = SimulatorPolicy(ModelPolicy(learner, prep.featurizer))
    t = time.perf_counter()
    pols["d3rlpy DiscreteCQL"] = D3rlpyPolicy(fit("cql", prep.train, 15, steps=steps), prep.featurizer)
    train_s["d3rlpy DiscreteCQL"] = time.perf_counter() - t
    pols["clinician"] = ClinicianPolicy()
    pols["oracle"] = OraclePolicy()
    rows = {}
    for name, pol in pols.items():
        s = rollout_summary(replay(pol, adm, repeats=args.repeats, seed=1))
        rows[name] = s
        print(name, json.dumps(s["survival"]))
    clin = rows["clinician"]["survival"]["value"]
    lines = ["| policy | survival | 95% CI | TCR | SS | ER per action | train s |", "|---|---:|---|---:|---:|---:|---:|"]
    for name, s in rows.items():
        sv = s["survival"]
        lines.append(f"| {name} | {sv['value']:.3f} | {sv['ci'][0]:.3f}–{sv['ci'][1]:.3f} | {s['tcr']['value']:.3f} | "
                     f"{s['ss']['value']:.3f} | {s['er']['value']:.4f} | {train_s.get(name, 0):.0f} |")
    h = rows["hybrid"]["survival"]["value"]
    goals = [
        ("hybrid ≥ clinician + 5 points", h >= clin + 0.05, f"{100 * (h - clin):+.1f} points"),
        ("hybrid ≥ d3rlpy DiscreteCQL", h >= rows["d3rlpy DiscreteCQL"]["survival"]["value"],
         f"{100 * (h - rows['d3rlpy DiscreteCQL']['survival']['value']):+.1f} points"),
        ("hybrid ≥ our ddqn", h >= rows["ddqn"]["survival"]["value"], f"{100 * (h - rows['ddqn']['survival']['value']):+.1f} points"),
    ]
    body = (f"`python benchmarks/bench_train.py quality --steps {steps} --repeats {args.repeats}"
            f"{' --variants' if args.variants else ''}` — {len(adm)} synth_8000 test patients × {args.repeats} "
            f"counterfactual rollouts = {len(adm) * args.repeats:,} episodes per policy; every learner trained for "
            f"{steps:,} gradient steps at batch 64 on the same {len(prep.train):,} transitions (seed 42). "
            "95% Wilson intervals over episodes (episodes of one patient are correlated, so they are optimistic).\n\n"
            + "\n".join(lines) + "\n\n" + "\n".join(f"- {g}: **{'met' if ok else 'NOT met'}** ({txt})" for g, ok, txt in goals))
    print(body)
    update_section("train-quality", "Policy quality on synth_8000", body)


def e2e(args) -> None:
    with tempfile.TemporaryDirectory() as d:
        env = {**os.environ, "CDS_COHORTS": str(Path(d) / "cohorts")}
        t = time.perf_counter()
        out = subprocess.run(["cds", "train", "--cohort", "synth_8000", "--out", str(Path(d) / "runs")],
                             env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if out.returncode != 0:
            raise SystemExit(out.stderr)
        run = Path(out.stdout.strip().splitlines()[-1][5:])
        man = json.loads((run / "manifest.json").read_text())
        met = json.loads((run / "metrics.json").read_text())
    timings = ", ".join(f"{k} {v:.0f} s" for k, v in man["timings"].items())
    surv = ", ".join(f"{k} {v['value']:.3f}" for k, v in met.get("survival", {}).items())
    body = (f"`python benchmarks/bench_train.py e2e` runs `cds train --cohort synth_8000` (default preset, "
            f"cohort generated first) in a fresh folder.\n\nWall time: **{wall:.0f} s** "
            f"(goal ≤ 600 s: **{'met' if wall <= 600 else 'NOT met'}**). Stages: {timings}.\n\n"
            f"Test-split survival written to metrics.json: {surv}.")
    print(body)
    update_section("train-e2e", "`cds train --cohort synth_8000` end to end", body)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["throughput", "quality", "e2e"])
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--variants", action="store_true", help="also measure the CQL and BCQ options (quality)")
    args = ap.parse_args()
    if args.what == "throughput":
        args.steps = args.steps or 3000
        args.repeats = args.repeats or 3
        throughput(args)
    elif args.what == "quality":
        args.repeats = args.repeats or 5
        quality(args)
    else:
        e2e(args)


if __name__ == "__main__":
    main()
