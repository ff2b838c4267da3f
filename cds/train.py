"""`cds train --cohort NAME`: cohort -> prepared data -> learner -> evaluated run directory.

Each step is a plain function of the pipeline; this module only strings them together
and writes the run directory (see cds/runs.py for its contract).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
import numpy as np
import pandas as pd

from .cohort.generate import NAME_RE, generate_cohort
from .cohort.store import cohort_path, load_cohort, read_meta
from .errors import CdsInputError
from .io import atomic_path, write_json
from .policy import ModelPolicy, SimulatorPolicy
from .prepare import Featurizer, Prepared, prepare
from .prepare.split import Split
from .rl.config import ALGOS, PRESETS, LearnerConfig, preset
from .rl.learner import load_model, save_model, train_offline
from .runs import code_version, new_run_id, read_manifest, unique_run_dir, write_manifest

TRAIN_CONFIG_VERSION = 1
ERR_PRESET = "--preset {value!r} is not one of {choices}"
ERR_ALGO = "--algo {value!r} is not one of {choices}"
ERR_RESUME_DONE = "run {run} is complete (it has a manifest.json): nothing to resume"
ERR_RESUME_EMPTY = "--resume {run}: no config.json there, so it is not a cds run directory"


@dataclass(frozen=True)
class TrainOptions:
    cohort: str = "synth_8000"
    preset: str = "default"
    algo: str = "hybrid"
    seed: int = 42
    steps: int | None = None  # gradient-step budget; None = the preset's
    out: str = "runs"
    include_sensitive: bool = False  # add the sensitive attributes to the state
    shield: bool = True
    cql_alpha: float | None = None
    bcq_threshold: float | None = None
    eval_repeats: int = 5  # counterfactual rollouts per test patient
    checkpoint_every: int = 2000
    reports: bool = True
    fairness_reweight: bool = False  # adaptive group re-weighting of the TD loss (cds/fairness/reweight.py)
    fairness_attribute: str | None = None  # its groups: this sensitive attribute (default race, else the first)
    version: int = TRAIN_CONFIG_VERSION
    # learner hyperparameters over the preset: LearnerConfig keys, and "network.<key>" for NetworkConfig
    learner_overrides: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise CdsInputError(ERR_PRESET.format(value=self.preset, choices=", ".join(PRESETS)))
        if self.algo not in ALGOS:
            raise CdsInputError(ERR_ALGO.format(value=self.algo, choices=", ".join(ALGOS)))
        if self.steps is not None and self.steps < 1:
            raise CdsInputError(f"--steps must be at least 1, got {self.steps}")

    def learner_config(self) -> LearnerConfig:
        changes = {"seed": self.seed}
        if self.steps is not None:
            changes["max_steps"] = self.steps
            changes["steps_per_epoch"] = min(PRESETS[self.preset].steps_per_epoch, max(1, self.steps // 10))
        if self.cql_alpha is not None:
            changes["cql_alpha"] = self.cql_alpha
        if self.bcq_threshold is not None:
            changes["bcq_threshold"] = self.bcq_threshold
        try:
            cfg = preset(self.preset, self.algo, **changes)
            top = {k: v for k, v in self.learner_overrides.items() if not k.startswith("network.")}
            net = {k[len("network."):]: v for k, v in self.learner_overrides.items() if k.startswith("network.")}
            if net:
                top["network"] = type(cfg.network).from_dict({**cfg.network.to_dict(), **net})
            return cfg.replace(**top) if top else cfg
        except ValueError as exc:
            raise CdsInputError(str(exc)) from None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainOptions":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CdsInputError(f"config.json: unknown train option(s) {unknown}; valid: {sorted(names)}")
        return cls(**d)


def ensure_cohort(name: str):
    """Load the cohort; a built-in synthetic cohort that does not exist yet is generated first."""
    path = cohort_path(name)
    if not (path / "cohort.json").exists() and NAME_RE.match(str(name)):
        generate_cohort(str(name))
    return load_cohort(name)


class _Progress:
    """A one-line progress bar on stderr: step, steps/s, loss and MSBE."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self.last = 0.0

    def __call__(self, step: int, total: int, info: dict) -> None:
        now = time.perf_counter()
        if not self.enabled or (now - self.last < 0.5 and step < total):
            return
        self.last = now
        frac = step / total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        msbe = info.get("msbe")
        sys.stderr.write(f"\r[{bar}] {step}/{total}  {info.get('steps_per_s', float('nan')):.0f} steps/s  "
                         f"loss {info.get('loss', float('nan')):.4f}  msbe {msbe if msbe is None else f'{msbe:.4f}'}   ")
        if step >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def train(opts: TrainOptions, *, resume: str | Path | None = None, progress: bool = True) -> Path:
    """Run the whole job; returns the run directory (its manifest.json is written last).

    Torch runs on one thread throughout: batch-64 updates, batched explanations and
    rollouts of these small networks are fastest that way on CPU (two threads made the
    explanation step of a small run 8x slower on a busy 2-core machine).
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train(opts, resume=resume, progress=progress)
    finally:
        torch.set_num_threads(threads)


def _train(opts: TrainOptions, *, resume: str | Path | None, progress: bool) -> Path:
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    if resume is not None:
        run_dir = Path(resume)
        if (run_dir / "manifest.json").exists():
            raise CdsInputError(ERR_RESUME_DONE.format(run=run_dir))
        if not (run_dir / "config.json").exists():
            raise CdsInputError(ERR_RESUME_EMPTY.format(run=run_dir))
        saved = json.loads((run_dir / "config.json").read_text())
        opts = TrainOptions.from_dict(saved["train"])
    cohort = ensure_cohort(opts.cohort)
    timings["cohort_s"] = time.perf_counter() - t0
    lcfg = opts.learner_config()
    fairness_attribute(opts, cohort)
    if resume is None:
        run_dir = unique_run_dir(Path(opts.out), new_run_id(cohort.name, opts.algo))
        run_dir.mkdir(parents=True)
        write_json(run_dir / "config.json", {"train": opts.to_dict(), "learner": lcfg.to_dict()})

    t = time.perf_counter()
    prep = prepare(cohort, seed=opts.seed, include_sensitive=opts.include_sensitive)
    prep.featurizer.save(run_dir / "featurizer.json")
    write_json(run_dir / "split.json", prep.split.to_dict())
    timings["prepare_s"] = time.perf_counter() - t

    log(f"training {opts.algo} ({opts.preset} preset) on {cohort.name}: {len(prep.train)} train / "
        f"{len(prep.val)} val transitions, {prep.featurizer.n_features} features, {cohort.n_actions} actions")
    from .explain.pipeline import RuleRefitter

    refit = RuleRefitter(cohort, prep, shield=opts.shield)  # Algorithm 1, step 12, every 10 epochs
    reweight, fair_attr = _reweighter(opts, cohort, prep)
    t = time.perf_counter()
    learner, history = train_offline(prep.train, lcfg, val=prep.val, checkpoint_dir=run_dir / "checkpoint",
                                     checkpoint_every=opts.checkpoint_every, resume=resume is not None,
                                     progress=_Progress(progress), n_actions=cohort.n_actions,
                                     on_epoch=refit, reweight=reweight)
    timings["train_s"] = time.perf_counter() - t
    save_model(run_dir, learner, {"cohort": cohort.name, "features": prep.featurizer.names,
                                  "action_labels": cohort.action_labels})
    write_json(run_dir / "history.json", history)

    t = time.perf_counter()
    policy = ModelPolicy(learner, prep.featurizer, shield=opts.shield)
    metrics = {"train": _train_metrics(history), "shield": {"enabled": policy.shield}}
    if reweight is not None:
        from .fairness.reweight import summary

        metrics["fairness_reweight"] = summary(history, fair_attr)
    recs = recommendations_table(cohort, prep, policy)
    with atomic_path(run_dir / "recommendations.parquet") as tmp:
        recs.to_parquet(tmp, index=False)
    metrics["shield"]["override_rate_test"] = float(recs["shield_overridden"].mean()) if policy.shield else 0.0
    metrics["agreement_with_clinician_test"] = float((recs["recommended_action"] == recs["clinician_action"]).mean())
    if cohort.has_simulator:
        log(f"evaluating on {len(prep.split.test)} test patients x {opts.eval_repeats} counterfactual rollouts")
        metrics.update(simulator_metrics(cohort, prep.split, policy, opts))
    else:
        from .evaluate.ope import wis_summary

        metrics["ope"] = wis_summary(prep, policy, cohort)
    timings["evaluate_s"] = time.perf_counter() - t
    artifacts = {"config": "config.json", "model": "model.safetensors", "featurizer": "featurizer.json",
                 "split": "split.json", "history": "history.json", "metrics": "metrics.json",
                 "recommendations": "recommendations.parquet", "checkpoint": "checkpoint"}

    t = time.perf_counter()
    from .explain.pipeline import explain_run

    log("explanations: rules, attention and LRP; fidelity, faithfulness and latency")
    artifacts.update(explain_run(run_dir, cohort, prep, policy, opts))
    metrics["explanation"] = json.loads((run_dir / artifacts["explanation_metrics"]).read_text())["explanation"]
    metrics["explanation"]["rules_during_training"] = refit.records
    timings["explain_s"] = time.perf_counter() - t
    write_json(run_dir / "metrics.json", metrics)

    timings["total_s"] = time.perf_counter() - t0
    cmeta = read_meta(cohort.path)[1]
    manifest = {
        "run_id": run_dir.name,
        "cohort": {"name": cohort.name, "path": str(cohort.path), "kind": cohort.kind, "sha256": cohort.sha256,
                   "files": cmeta["files"]},
        "seed": opts.seed,
        "config": {"train": opts.to_dict(), "learner": lcfg.to_dict()},
        "code_version": code_version(),
        "timings": {k: round(v, 3) for k, v in timings.items()},
        "artifacts": artifacts,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_manifest(run_dir, manifest)
    # steps that read the finished run and add their artifacts to its manifest
    t = time.perf_counter()
    from .fairness.run import audit_trained_run

    audit_trained_run(run_dir, write_pdf=opts.reports, log=log)  # skipped, with the reason, without attributes
    _add_timing(run_dir, "audit_s", time.perf_counter() - t, t0)
    if opts.reports:
        from .reports.patient import write_patient_reports

        t = time.perf_counter()
        log(f"patient reports of the {len(prep.split.test)} test stays")
        done = write_patient_reports(run_dir, split="test")
        log(f"  {len(done.paths)} PDFs in {done.seconds:.1f} s ({done.per_second:.1f}/s)")
        _add_timing(run_dir, "reports_s", time.perf_counter() - t, t0)
    return run_dir


def fairness_attribute(opts: TrainOptions, cohort) -> str | None:
    """The attribute ``--fairness-reweight`` balances (checked before anything is written)."""
    if not opts.fairness_reweight:
        return None
    from .fairness.reweight import ERR_ATTRIBUTE

    choices = [a for a in cohort.sensitive if a in cohort.stays.columns]
    attr = opts.fairness_attribute or ("race" if "race" in choices else (choices[0] if choices else None))
    if attr not in choices:
        raise CdsInputError(ERR_ATTRIBUTE.format(value=attr, cohort=cohort.name, choices=", ".join(choices) or "none"))
    return attr


def _reweighter(opts: TrainOptions, cohort, prep: Prepared):
    """The group re-weighter of ``--fairness-reweight`` (or None) and its attribute."""
    if not opts.fairness_reweight:
        return None, None
    from .fairness.reweight import GroupReweighter, stay_groups

    attr = fairness_attribute(opts, cohort)
    groups, names = stay_groups(prep.train.stay_id, cohort.stays, attr)
    log(f"fairness re-weighting of the TD loss across {attr} groups: {', '.join(names)}")
    return GroupReweighter(groups, names), attr


def _add_timing(run_dir: Path, key: str, seconds: float, t0: float) -> None:
    manifest = read_manifest(run_dir)
    manifest["timings"][key] = round(seconds, 3)
    manifest["timings"]["total_s"] = round(time.perf_counter() - t0, 3)
    write_manifest(run_dir, manifest)


def _train_metrics(history: list[dict]) -> dict:
    if not history:
        return {}
    last = history[-1]
    return {"epochs": len(history), "steps": last["step"], "loss": last["loss"], "msbe_train": last["msbe_train"],
            "msbe_val": last["msbe_val"], "steps_per_s_median": float(np.median([h["steps_per_s"] for h in history])),
            "loss_curve": [h["loss"] for h in history], "msbe_val_curve": [h["msbe_val"] for h in history]}


def recommendations_table(cohort, prep: Prepared, policy: ModelPolicy) -> pd.DataFrame:
    """One row per test (stay_id, step): recommendation, clinician and oracle action, Q-values."""
    tl = cohort.timeline[cohort.timeline["stay_id"].isin(prep.split.test)].sort_values(["stay_id", "step"])
    tl = tl.reset_index(drop=True)
    attrs = tl[["stay_id"]].merge(cohort.stays, on="stay_id", how="left")
    clinical = prep.featurizer.clinical(tl)
    dec = policy.decide(clinical, prep.featurizer.scale(clinical, attrs if prep.featurizer.sensitive else None))
    out = {"stay_id": tl["stay_id"].to_numpy(), "step": tl["step"].to_numpy()}
    for a in cohort.sensitive:
        if a in attrs:
            out[a] = attrs[a].astype(str).to_numpy()
    out["clinician_action"] = tl["action"].to_numpy(np.int64)
    out["recommended_action"] = dec.actions.astype(np.int64)
    out["greedy_action"] = dec.greedy.astype(np.int64)
    if cohort.has_simulator:
        out["oracle_action"] = logged_oracle_actions(cohort, tl)
    for j in range(dec.q_values.shape[1]):
        out[f"q_{j}"] = dec.q_values[:, j].astype(np.float32)
    out["shield_overridden"] = dec.overridden
    if policy.shield:
        from .simulator.safety import is_unsafe

        vals = policy.values(clinical)
        out["clinician_unsafe"] = is_unsafe(vals, out["clinician_action"])
        out["recommended_unsafe"] = is_unsafe(vals, out["recommended_action"])
    out["behaviour_prob"] = tl["behaviour_prob"].to_numpy(np.float64)
    out["reward"] = tl["reward"].to_numpy(np.float64)
    outcome = cohort.stays.set_index("stay_id")["outcome"]
    out["outcome"] = outcome.loc[tl["stay_id"]].to_numpy(np.int64)
    return pd.DataFrame(out)


def logged_oracle_actions(cohort, tl: pd.DataFrame) -> np.ndarray:
    from .simulator import physiology as phys
    from .simulator.policies import oracle_actions

    lat = tl[["stay_id", "step"]].merge(cohort.tables["truth_latent"].rename(columns={"bloc": "step"}),
                                        on=["stay_id", "step"], how="left")
    par = tl[["stay_id"]].merge(cohort.tables["truth_params"], on="stay_id", how="left")
    state = phys.LatentState(**{k: lat[k].to_numpy(float) for k in phys.LATENT_NAMES})
    params = phys.PatientParams(**{k: par[k].to_numpy(float) for k in phys.PARAM_NAMES})
    return oracle_actions(state, params).astype(np.int64)


def simulator_metrics(cohort, split: Split, policy: ModelPolicy, opts: TrainOptions) -> dict:
    from .evaluate.survival import replay, rollout_summary
    from .simulator.admissions import admissions
    from .simulator.policies import ClinicianPolicy, OraclePolicy

    adm = admissions(cohort, split.test)
    pols = {opts.algo: SimulatorPolicy(policy), "clinician": ClinicianPolicy(), "oracle": OraclePolicy()}
    summaries = {name: rollout_summary(replay(p, adm, repeats=opts.eval_repeats, seed=opts.seed + 1))
                 for name, p in pols.items()}
    return {
        "survival": {k: s["survival"] for k, s in summaries.items()},
        "simulator": {k: {m: s[m] for m in ("tcr", "ss", "er", "mean_return", "episodes")} for k, s in summaries.items()},
        "evaluation": {"patients": int(len(adm)), "repeats": opts.eval_repeats,
                       "note": "counterfactual rollouts of the test patients, same admissions and seed for every policy"},
    }


def load_policy(run_dir: Path, *, shield: bool | None = None) -> tuple[ModelPolicy, dict]:
    """The trained policy of a run, from its safetensors model and featurizer JSON."""
    manifest = read_manifest(run_dir)
    model = load_model(run_dir / manifest["artifacts"]["model"])
    feat = Featurizer.load(run_dir / manifest["artifacts"]["featurizer"])
    use_shield = manifest["config"]["train"]["shield"] if shield is None else shield
    return ModelPolicy(model.learner, feat, shield=use_shield), manifest
