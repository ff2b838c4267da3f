"""`cds evaluate --run RUN`: the run's policy against its baselines, in the simulator and off-policy.

One plain function, :func:`evaluate_run`, strings the steps together:

1. the run's cohort and prepared data (the same split and featurizer as training);
2. the policies: the run's model (with the shield as the run used it), our ddqn and dqn and
   d3rlpy's discrete algorithms trained on the same training transitions with the run's step
   budget (cached in ``<run>/baselines/<name>/`` as safetensors), the simulator's clinician,
   a uniform random policy and the oracle;
3. ``episodes`` rollouts of every policy from the same resampled test admissions and the same
   seed: TCR, SS, DA, ER, survival and the true discounted value (docs/metrics.md §6);
4. the statistics of paper Table 2 against DDQN (cds.evaluate.stats);
5. the same rollouts under 5 / 10 / 20 % observation noise;
6. latency of a recommendation (plus its explanation, for the hybrid), MSBE on the test split;
7. off-policy estimates (cds.evaluate.ope) beside the simulator's true values;
8. ``<run>/evaluation.json``, ``<run>/reports/evaluation.pdf`` and the manifest's artifacts.

A run of a cohort without a simulator (an imported one) is compared off-policy only, by
cds.evaluate.offpolicy, into the same files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import CdsInputError
from ..io import write_json
from ..runs import read_manifest, resolve_run, write_manifest
from . import stats
from .survival import discounted_returns, proportion

POLICY_NAMES = ("hybrid", "ddqn", "dqn", "clinician", "random", "oracle", "d3rlpy_dqn", "d3rlpy_doubledqn",
                "d3rlpy_cql", "d3rlpy_bcq", "d3rlpy_bc")
D3RLPY_NAMES = {"d3rlpy_dqn": "dqn", "d3rlpy_doubledqn": "doubledqn", "d3rlpy_cql": "cql",
                "d3rlpy_bcq": "bcq", "d3rlpy_bc": "bc"}
OUR_BASELINES = ("ddqn", "dqn")
TRAINED = OUR_BASELINES + tuple(D3RLPY_NAMES)
DEFAULT_NOISE = (0.0, 0.05, 0.1, 0.2)
REFERENCE = "ddqn"
METRICS = ("tcr", "ss", "da", "er")
BASELINES_DIR = "baselines"
DEFAULT_JSON = "evaluation.json"
DEFAULT_PDF = Path("reports") / "evaluation.pdf"
CACHE_VERSION = 1

ERR_BASELINE = "--baselines {value!r} is not one of {choices}"
ERR_BASELINES_EMPTY = "--baselines is empty; valid: {choices}"
ERR_NOISE = "--noise {value!r} is not a number in [0, 1]"
ERR_NOISE_EMPTY = "--noise is empty; give levels such as 0,0.05,0.1,0.2"
ERR_EPISODES = "--episodes must be at least 1, got {value}"
ERR_OPTION = "evaluate option {name} {rule}, got {value!r}"
ERR_UNKNOWN_OPTION = "unknown evaluate option(s) {names}; valid: {choices}"
ERR_SPLIT = "run {run}: the cohort's {what} no longer match the run's {file} (was the cohort regenerated?)"
ERR_SWEEP_READ = "--sweep {path}: cannot read it as JSON ({reason})"
ERR_SWEEP_SHAPE = "--sweep {path}: {reason}"

LATENCY_NOTE = {"hybrid": "recommendation plus its explanation (cds.explain.explanation.Explainer.explain)",
                "learned": "recommendation only (greedy action; no explanation exists for this policy)"}


# ----------------------------------------------------------------------------- options
def parse_baselines(value: str | Sequence[str] | None) -> tuple[str, ...]:
    """``"ddqn,d3rlpy_cql"`` -> ("ddqn", "d3rlpy_cql"); every name checked against POLICY_NAMES.
    The hybrid is always evaluated; naming it is allowed."""
    if value is None:
        return POLICY_NAMES[1:]
    items = [v.strip() for v in (value.split(",") if isinstance(value, str) else value)]
    items = [v for v in items if v]
    if not items:
        raise CdsInputError(ERR_BASELINES_EMPTY.format(choices=", ".join(POLICY_NAMES)))
    for v in items:
        if v not in POLICY_NAMES:
            raise CdsInputError(ERR_BASELINE.format(value=v, choices=", ".join(POLICY_NAMES)))
    return tuple(v for v in dict.fromkeys(items) if v != "hybrid")


def parse_noise(value: str | Sequence[float] | None) -> tuple[float, ...]:
    """``"0,0.05,0.1"`` -> (0.0, 0.05, 0.1): sorted, unique, each in [0, 1]; 0 is always included."""
    if value is None:
        return DEFAULT_NOISE
    items = [v.strip() for v in value.split(",")] if isinstance(value, str) else list(value)
    items = [v for v in items if v != ""]
    if not items:
        raise CdsInputError(ERR_NOISE_EMPTY)
    levels = []
    for v in items:
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise CdsInputError(ERR_NOISE.format(value=v)) from None
        if not 0.0 <= x <= 1.0:  # also rejects nan
            raise CdsInputError(ERR_NOISE.format(value=v))
        levels.append(x)
    return tuple(sorted(set(levels) | {0.0}))


@dataclass(frozen=True)
class EvaluateOptions:
    episodes: int = 20_000  # rollouts per policy, resampled from the test admissions
    noise: tuple[float, ...] = DEFAULT_NOISE  # relative Gaussian observation noise levels
    baselines: tuple[str, ...] = POLICY_NAMES[1:]  # the hybrid is always evaluated
    ope: bool = True
    sweep: str | None = None  # a `cds sweep` results.json for the sensitivity section
    seed: int = 0
    latency_states: int = 200  # test states timed one at a time per policy
    n_boot: int = 1000  # bootstrap resamples (OPE intervals, value intervals)
    fqe_boot: int = 100  # FQE refits on resamples of the training patients (0: no FQE/WDR interval)
    pdf: bool = True

    def __post_init__(self):
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise CdsInputError(ERR_EPISODES.format(value=self.episodes))
        object.__setattr__(self, "noise", parse_noise(self.noise))
        object.__setattr__(self, "baselines", parse_baselines(self.baselines))
        for name, lo in (("latency_states", 1), ("n_boot", 1), ("fqe_boot", 0), ("seed", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise CdsInputError(ERR_OPTION.format(name=name, rule=f"must be an integer >= {lo}", value=v))

    @property
    def policies(self) -> tuple[str, ...]:
        return ("hybrid",) + tuple(p for p in POLICY_NAMES[1:] if p in self.baselines)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["noise"], d["baselines"] = list(self.noise), list(self.baselines)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "EvaluateOptions":
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise CdsInputError(ERR_UNKNOWN_OPTION.format(names=unknown, choices=names))
        return cls(**d)


@dataclass(frozen=True)
class EvaluationResult:
    evaluation: dict
    json_path: Path
    pdf_path: Path | None


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- metrics of a rollout
def rollout_metrics(r, *, gamma: float) -> dict:
    """TCR, SS, DA, ER and survival with Wilson intervals, counts, and the discounted value of a
    :class:`cds.simulator.env.Rollout` (definitions: docs/metrics.md §6)."""
    n = int(len(r.died))
    m = int(r.in_icu.sum())
    counts = {"tcr": (int(r.discharged.sum()), n), "survival": (int(r.survived.sum()), n),
              "ss": (m - int(r.unsafe.sum()), m), "er": (int(r.critical.sum()), m)}
    if r.oracle_actions is not None:
        counts["da"] = (int(((r.actions == r.oracle_actions) & r.in_icu).sum()), m)
    props = {k: proportion(*c) for k, c in counts.items()}
    g = discounted_returns(r, gamma)
    return {"values": {k: p["value"] for k, p in props.items()}, "ci": {k: _clamp(p) for k, p in props.items()},
            "counts": counts, "returns": g, "episodes": n, "actions": m}


def _clamp(p: dict) -> list[float]:
    """A Wilson interval made to contain its point estimate despite rounding (e.g. 1 - 1e-16 at p = 1)."""
    lo, hi = p["ci"]
    v = p["value"]
    return [max(0.0, min(lo, v)), min(1.0, max(hi, v))]


def value_ci(returns: np.ndarray, *, n_boot: int, seed: int) -> list[float]:
    """95% bootstrap percentile interval of the mean over episodes."""
    rng = np.random.default_rng(seed)
    n = len(returns)
    means = np.empty(n_boot)
    for b in range(n_boot):  # row by row: n_boot x n indices at once would not fit for 20k episodes
        means[b] = returns[rng.integers(0, n, n)].mean()
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def measure_latency(fn: Callable[[int], object], n: int, *, warmup: int = 5) -> dict:
    """Wall time of ``fn(i)`` for i in 0..n-1, one call each, after ``warmup`` untimed calls."""
    for i in range(min(warmup, n)):
        fn(i)
    t = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        t[i] = (time.perf_counter() - t0) * 1e3
    return {"mean": float(t.mean()), "p95": float(np.percentile(t, 95)), "n": int(n)}


# ----------------------------------------------------------------------------- policies
@dataclass
class Contender:
    """One evaluated policy: how it acts in the simulator and, where defined, on logged states."""

    name: str
    sim: object  # reset(view) / act(view, rng) -> (actions, probs)
    decide: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None  # (clinical, scaled) -> actions
    msbe: Callable[[], float] | None = None
    latency: Callable[[np.ndarray, np.ndarray], object] | None = None  # one state -> recommendation
    latency_measures: str | None = None
    info: dict = dataclasses.field(default_factory=dict)


def _data_sha(tr) -> str:
    h = hashlib.sha256()
    for a in (tr.obs, tr.action, tr.reward, tr.next_obs, tr.terminal, tr.timeout):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _cache_ok(folder: Path, expected: dict) -> bool:
    meta_path = folder / "baseline.json"
    if not (meta_path.is_file() and (folder / "model.safetensors").is_file()):
        return False
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError):
        return False
    return all(meta.get(k) == v for k, v in expected.items())


def _train_ours(name: str, folder: Path, prep, lcfg, train_opts: dict, n_actions: int, data_sha: str):
    """Our ddqn / dqn with the run's preset, step budget, epoch length and seed; cached."""
    from ..rl.config import preset
    from ..rl.learner import load_model, save_model, train_offline

    cfg = preset(train_opts.get("preset", "default"), name, max_steps=lcfg.max_steps,
                 steps_per_epoch=lcfg.steps_per_epoch, seed=lcfg.seed)
    expected = {"version": CACHE_VERSION, "name": name, "config": cfg.to_dict(), "data_sha256": data_sha}
    if _cache_ok(folder, expected):
        meta = json.loads((folder / "baseline.json").read_text())
        return load_model(folder / "model.safetensors").learner, {**_train_info(meta), "cached": True}
    log(f"training baseline {name}: {cfg.max_steps} gradient steps on {len(prep.train)} transitions")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t = time.perf_counter()
    try:
        learner, history = train_offline(prep.train, cfg, val=prep.val, n_actions=n_actions)
    finally:
        torch.set_num_threads(threads)
    train_s = time.perf_counter() - t
    folder.mkdir(parents=True, exist_ok=True)
    save_model(folder, learner, {"baseline": name})
    meta = {**expected, "kind": "cds", "steps": int(history[-1]["step"]) if history else 0,
            "train_s": round(train_s, 3), "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json(folder / "baseline.json", meta)
    # evaluate what was saved (target = online, as for the run's own model), so a cached rerun is identical
    return load_model(folder / "model.safetensors").learner, {**_train_info(meta), "cached": False}


def _train_d3rlpy(name: str, folder: Path, prep, lcfg, n_actions: int, data_sha: str):
    """d3rlpy's algorithm on the same transitions, batch size, learning rate, gamma and step budget."""
    from .d3rlpy_baselines import fit, load_algo, save_algo

    algo_name = D3RLPY_NAMES[name]
    settings = {"algo": algo_name, "steps": lcfg.max_steps, "batch_size": lcfg.batch_size,
                "learning_rate": lcfg.lr, "gamma": lcfg.gamma, "seed": lcfg.seed}
    expected = {"version": CACHE_VERSION, "name": name, "config": settings, "data_sha256": data_sha}
    if _cache_ok(folder, expected):
        meta = json.loads((folder / "baseline.json").read_text())
        return load_algo(folder / "model.safetensors")[0], {**_train_info(meta), "cached": True}
    log(f"training baseline {name} (d3rlpy): {lcfg.max_steps} gradient steps on {len(prep.train)} transitions")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t = time.perf_counter()
    try:
        algo = fit(algo_name, prep.train, n_actions, steps=lcfg.max_steps, seed=lcfg.seed,
                   batch_size=lcfg.batch_size, learning_rate=lcfg.lr, gamma=lcfg.gamma,
                   steps_per_epoch=lcfg.max_steps)
    finally:
        torch.set_num_threads(threads)
    train_s = time.perf_counter() - t
    folder.mkdir(parents=True, exist_ok=True)
    save_algo(folder / "model.safetensors", algo, algo_name, n_features=prep.train.n_features,
              n_actions=n_actions, batch_size=lcfg.batch_size, learning_rate=lcfg.lr, gamma=lcfg.gamma)
    meta = {**expected, "kind": "d3rlpy", "steps": lcfg.max_steps, "train_s": round(train_s, 3),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json(folder / "baseline.json", meta)
    return algo, {**_train_info(meta), "cached": False}


def _train_info(meta: dict) -> dict:
    return {"steps": meta.get("steps"), "train_s": meta.get("train_s"), "created": meta.get("created"),
            "artifact": f"{BASELINES_DIR}/{meta['name']}/model.safetensors"}


def _d3rlpy_decide(algo):
    def decide(clinical, scaled):
        return np.asarray(algo.predict(np.asarray(scaled, np.float32)), dtype=np.int64)
    return decide


def build_contenders(run_dir: Path, manifest: dict, cohort, prep, opts: EvaluateOptions) -> list[Contender]:
    from ..policy import ModelPolicy, SimulatorPolicy
    from ..rl.config import LearnerConfig
    from ..simulator.policies import ClinicianPolicy, OraclePolicy, RandomPolicy
    from ..train import load_policy
    from .d3rlpy_baselines import D3rlpyPolicy
    from .d3rlpy_baselines import msbe as d3rlpy_msbe

    train_opts = manifest["config"]["train"]
    lcfg = LearnerConfig.from_dict(manifest["config"]["learner"])
    n_actions = cohort.n_actions
    data_sha = _data_sha(prep.train)
    test = prep.test
    out = []

    from ..explain.explanation import Explainer

    hybrid, _ = load_policy(run_dir)
    explainer = Explainer.from_run(run_dir)
    out.append(Contender(
        "hybrid", SimulatorPolicy(hybrid), decide=lambda c, s, p=hybrid: p.decide(c, s).actions,
        msbe=lambda lr=hybrid.learner: lr.msbe(test),
        latency=lambda c, s, e=explainer: e.explain(c, scaled=s), latency_measures=LATENCY_NOTE["hybrid"],
        info={"kind": "the run's model", "algo": lcfg.algo, "shield": bool(hybrid.shield),
              "artifact": manifest["artifacts"]["model"], "steps": lcfg.max_steps}))
    for name in opts.policies[1:]:
        folder = run_dir / BASELINES_DIR / name
        if name in OUR_BASELINES:
            learner, info = _train_ours(name, folder, prep, lcfg, train_opts, n_actions, data_sha)
            pol = ModelPolicy(learner, prep.featurizer, shield=False)
            out.append(Contender(
                name, SimulatorPolicy(pol), decide=lambda c, s, p=pol: p.decide(c, s).actions,
                msbe=lambda lr=learner: lr.msbe(test), latency=lambda c, s, p=pol: p.decide(c, s).actions,
                latency_measures=LATENCY_NOTE["learned"],
                info={"kind": "cds baseline (same data and step budget, no shield)", **info}))
        elif name in D3RLPY_NAMES:
            algo, info = _train_d3rlpy(name, folder, prep, lcfg, n_actions, data_sha)
            decide = _d3rlpy_decide(algo)
            has_q = D3RLPY_NAMES[name] != "bc"
            out.append(Contender(
                name, D3rlpyPolicy(algo, prep.featurizer), decide=decide,
                msbe=(lambda a=algo: d3rlpy_msbe(a, test, gamma=lcfg.gamma)) if has_q else None,
                latency=decide, latency_measures=LATENCY_NOTE["learned"],
                info={"kind": "d3rlpy baseline (same data, batch, learning rate and step budget)", **info,
                      **({} if has_q else {"msbe_note": "behaviour cloning has no Q-function"})}))
        elif name == "clinician":
            out.append(Contender(name, ClinicianPolicy(), info={
                "kind": "the simulator's clinician (the behaviour policy of the cohort)",
                "latency_note": "a bedside team, not a model: no latency", "msbe_note": "no Q-function"}))
        elif name == "random":
            out.append(Contender(name, RandomPolicy(), info={
                "kind": "uniform over the actions", "latency_note": "not a model",
                "msbe_note": "no Q-function"}))
        elif name == "oracle":
            out.append(Contender(name, OraclePolicy(), info={
                "kind": "plans on the true latent state and dynamics (an upper reference)",
                "latency_note": "reads the latent state, which no deployed policy can see",
                "msbe_note": "no Q-function"}))
    return out


# ----------------------------------------------------------------------------- run
def _load_run_data(run_dir: Path, manifest: dict):
    from ..cohort.store import load_cohort
    from ..prepare import prepare
    from ..prepare.split import Split

    run_id = manifest.get("run_id", run_dir.name)
    c = manifest.get("cohort", {})
    cohort = load_cohort(c.get("path") or c.get("name"))
    train_opts = manifest["config"]["train"]
    prep = prepare(cohort, seed=int(train_opts.get("seed", manifest.get("seed", 42))),
                   include_sensitive=bool(train_opts.get("include_sensitive", False)))
    arts = manifest.get("artifacts", {})
    saved = Split.from_dict(json.loads((run_dir / arts.get("split", "split.json")).read_text()))
    if any(not np.array_equal(getattr(saved, k), getattr(prep.split, k)) for k in ("train", "val", "test")):
        raise CdsInputError(ERR_SPLIT.format(run=run_id, what="stays", file="split.json"))
    saved_feat = json.loads((run_dir / arts.get("featurizer", "featurizer.json")).read_text())
    if json.loads(json.dumps(prep.featurizer.to_dict())) != saved_feat:
        raise CdsInputError(ERR_SPLIT.format(run=run_id, what="training statistics", file="featurizer.json"))
    return cohort, prep


def _rollout(contender: Contender, eps, *, seed: int, noise: float, with_oracle: bool):
    from ..simulator.env import SimConfig, rollout

    is_oracle = contender.name == "oracle"
    r = rollout(contender.sim, eps.params, eps.state, eps.demographics, np.random.default_rng(seed),
                SimConfig(sensor_noise=noise), with_oracle=with_oracle and not is_oracle)
    if with_oracle and is_oracle:  # the oracle's action is the oracle's action: DA = 1 by definition
        r = dataclasses.replace(r, oracle_actions=np.where(r.in_icu, r.actions, -1))
    return r


def evaluate_run(run: str | os.PathLike, *, options: EvaluateOptions = EvaluateOptions(),
                 json_path: str | os.PathLike | None = None, pdf_path: str | os.PathLike | None = None,
                 update_manifest: bool = True) -> EvaluationResult:
    """Evaluate a run directory (or ``latest``); writes ``<run>/evaluation.json`` and
    ``<run>/reports/evaluation.pdf`` and records both in the manifest. Torch runs on one thread
    (as in ``cds train``): the batched forward passes of the rollouts are fastest so on a shared
    2-core machine."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _evaluate_run(run, options=options, json_path=json_path, pdf_path=pdf_path,
                             update_manifest=update_manifest)
    finally:
        torch.set_num_threads(threads)


def _evaluate_run(run, *, options: EvaluateOptions, json_path, pdf_path, update_manifest: bool) -> EvaluationResult:
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    sweep = read_sweep(options.sweep) if options.sweep else None  # a bad --sweep fails before any work
    run_dir = resolve_run(run)
    manifest = read_manifest(run_dir)
    run_id = manifest.get("run_id", run_dir.name)
    from ..rl.config import LearnerConfig

    lcfg = LearnerConfig.from_dict(manifest["config"]["learner"])
    gamma = lcfg.gamma
    t = time.perf_counter()
    cohort, prep = _load_run_data(run_dir, manifest)
    timings["prepare_s"] = time.perf_counter() - t
    if not cohort.has_simulator:  # an imported cohort: the comparison by off-policy evaluation only
        from .offpolicy import write_offpolicy_evaluation

        return write_offpolicy_evaluation(run_dir, manifest, cohort, prep, options=options, gamma=gamma,
                                          json_path=json_path, pdf_path=pdf_path, update_manifest=update_manifest,
                                          timings=timings, t_start=t_all)

    t = time.perf_counter()
    contenders = build_contenders(run_dir, manifest, cohort, prep, options)
    timings["baselines_s"] = time.perf_counter() - t

    from ..simulator.admissions import admissions

    adm = admissions(cohort, prep.split.test)
    eps = adm.resample(options.episodes, np.random.default_rng(options.seed))
    sim_seed = options.seed + 1
    log(f"rollouts: {options.episodes} episodes per policy from {len(adm)} test patients, "
        f"{len(contenders)} policies, noise levels {list(options.noise)}")

    # ---- simulator metrics at noise 0
    t = time.perf_counter()
    per: dict[str, dict] = {}
    rollout_s: dict[str, float] = {}
    for c in contenders:
        t1 = time.perf_counter()
        r = _rollout(c, eps, seed=sim_seed, noise=0.0, with_oracle=True)
        rollout_s[c.name] = time.perf_counter() - t1
        per[c.name] = rollout_metrics(r, gamma=gamma)
        log(f"  {c.name}: TCR {per[c.name]['values']['tcr']:.3f}  SS {per[c.name]['values']['ss']:.3f}  "
            f"({rollout_s[c.name]:.1f} s)")
    timings["rollouts_s"] = time.perf_counter() - t

    # ---- latency and MSBE
    t = time.perf_counter()
    test = prep.test
    k = min(options.latency_states, len(test))
    pick = np.random.default_rng(options.seed).choice(len(test), size=k, replace=False) if k else np.array([], int)
    scaled = test.obs[pick]
    clinical = prep.featurizer.unscale(scaled)
    latency, msbe = {}, {}
    for c in contenders:
        if c.latency is not None and k:
            lat = measure_latency(lambda i, f=c.latency: f(clinical[i:i + 1], scaled[i:i + 1]), k)
            latency[c.name] = {**lat, "measures": c.latency_measures}
        else:
            latency[c.name] = None
        msbe[c.name] = float(c.msbe()) if c.msbe is not None else None
    timings["latency_msbe_s"] = time.perf_counter() - t

    # ---- noise robustness
    t = time.perf_counter()
    noise = noise_block(contenders, eps, per, options.noise, seed=sim_seed, gamma=gamma)
    timings["noise_s"] = time.perf_counter() - t

    # ---- off-policy estimates
    t = time.perf_counter()
    ope = ope_block(prep, cohort, contenders, per, options, gamma) if options.ope else {}
    timings["ope_s"] = time.perf_counter() - t

    policies = {}
    for c in contenders:
        m = per[c.name]
        v = m["values"]
        policies[c.name] = {
            "tcr": v["tcr"], "ss": v["ss"], "da": v.get("da"), "er": v["er"], "survival": v["survival"],
            "latency_ms": latency[c.name], "msbe": msbe[c.name],
            "value": float(m["returns"].mean()),
            "ci": {**m["ci"], "value": value_ci(m["returns"], n_boot=options.n_boot, seed=options.seed)},
            "counts": {k2: list(x) for k2, x in m["counts"].items()},
            "episodes": m["episodes"], "actions": m["actions"], "rollout_s": round(rollout_s[c.name], 3),
            **c.info,
        }
    evaluation = {
        "scope": _scope(run_dir, manifest, cohort, prep, adm, options, gamma),
        "policies": policies,
        "comparison": comparison_block(per, msbe),
        "ope": ope,
        "noise": noise,
        "sensitivity": sweep,
        "definitions": "docs/metrics.md §6",
    }
    timings["total_s"] = time.perf_counter() - t_all
    evaluation["timings"] = {k2: round(v2, 3) for k2, v2 in timings.items()}

    json_out = Path(json_path) if json_path is not None else run_dir / DEFAULT_JSON
    pdf_out = Path(pdf_path) if pdf_path is not None else run_dir / DEFAULT_PDF
    if options.pdf:
        from .report import write_evaluation_pdf

        write_evaluation_pdf(evaluation, pdf_out)
    write_json(json_out, evaluation)
    if update_manifest:
        _record_artifacts(run_dir, json_out, pdf_out if options.pdf else None,
                          run_dir / BASELINES_DIR if any(c.name in TRAINED for c in contenders) else None)
    log(f"evaluation of {run_id} done in {timings['total_s']:.0f} s")
    return EvaluationResult(evaluation, json_out, pdf_out if options.pdf else None)


def _scope(run_dir, manifest, cohort, prep, adm, options, gamma) -> dict:
    train_opts = manifest["config"]["train"]
    return {
        "run_id": manifest.get("run_id", run_dir.name), "run_path": str(run_dir.resolve()),
        "cohort": {"name": cohort.name, "kind": cohort.kind, "sha256": manifest.get("cohort", {}).get("sha256")},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "code_version": __version__,
        "run_code_version": manifest.get("code_version"), "algo": train_opts.get("algo"),
        "shield": train_opts.get("shield"), "preset": train_opts.get("preset"),
        "steps": manifest["config"]["learner"].get("max_steps"), "gamma": gamma,
        "test_patients": int(len(adm)), "test_transitions": int(len(prep.test)),
        "train_transitions": int(len(prep.train)), "episodes": options.episodes,
        "simulator_seed": options.seed + 1, "admission_seed": options.seed,
        "reference": REFERENCE, "options": options.to_dict(),
        "note": ("every policy is rolled out from the same resampled test admissions with a generator started "
                 "from the same seed; episodes of one patient are correlated, so intervals over episodes are "
                 "optimistic about the patient population"),
    }


def comparison_block(per: Mapping[str, dict], msbe: Mapping[str, float | None], *,
                     reference: str = REFERENCE) -> dict:
    """Paper Table 2: every policy against the reference (DDQN) on TCR, SS, DA and ER, with the
    difference, its 95% CI, Cohen's d, the z test's p and the Holm-corrected p; an ANOVA across
    all policies per metric; MSBE differences (no test: one number per model)."""
    if reference not in per:
        return {"reference": None, "reason": f"{reference} was not evaluated (see --baselines)"}
    out = {"reference": reference, "correction": "holm", "alpha": 0.05, "metrics": {}}
    for metric in METRICS:
        counts = {n: tuple(m["counts"][metric]) for n, m in per.items() if metric in m["counts"]}
        if reference not in counts:
            continue
        block = {"rows": stats.compare_to_reference(counts, reference)}
        try:
            block["anova"] = stats.anova(stats.binary_groups(counts))
        except ValueError as exc:
            block["anova"] = {"reason": str(exc)}
        out["metrics"][metric] = block
    ref = msbe.get(reference)
    out["msbe_delta"] = {n: (v - ref if v is not None and ref is not None else None)
                         for n, v in msbe.items() if n != reference}
    return out


def noise_block(contenders, eps, per, levels, *, seed: int, gamma: float) -> dict:
    """TCR and SS of every policy at each observation-noise level (same admissions and seed)."""
    out = {"levels": list(levels), "episodes": len(eps), "policies": {}, "tcr_loss": {},
           "note": ("sensor_noise adds relative Gaussian noise to every charted value (SimConfig.sensor_noise); "
                    "the oracle reads the latent state, so noise does not reach it and it is not rerun")}
    for c in contenders:
        if c.name == "oracle":
            continue
        rows = []
        for lv in levels:
            m = per[c.name] if lv == 0.0 else rollout_metrics(_rollout(c, eps, seed=seed, noise=lv, with_oracle=False),
                                                                gamma=gamma)
            rows.append({"level": lv, "tcr": m["values"]["tcr"], "tcr_ci": m["ci"]["tcr"], "ss": m["values"]["ss"],
                         "ss_ci": m["ci"]["ss"], "er": m["values"]["er"], "tcr_counts": list(m["counts"]["tcr"])})
        log(f"  noise {c.name}: TCR " + " ".join(f"{r['tcr']:.3f}" for r in rows))
        out["policies"][c.name] = rows
        t0, t1 = rows[0]["tcr"], rows[-1]["tcr"]
        diff = stats.proportion_difference(*rows[-1]["tcr_counts"], *rows[0]["tcr_counts"])
        out["tcr_loss"][c.name] = {"level": rows[-1]["level"], "points": t0 - t1,
                                   "relative": (t0 - t1) / t0 if t0 > 0 else None,
                                   "delta_ci": diff["ci"], "p": diff["p"]}
    return out


# ----------------------------------------------------------------------------- off-policy evaluation
def ope_block(prep, cohort, contenders, per, options: EvaluateOptions, gamma: float) -> dict:
    """OPE estimates (cds.evaluate.ope.ope_estimates) of the deterministic policies that act on the
    logged observations, with the simulator's true value and each estimate's error."""
    from .ope import ope_estimates

    deciders = {c.name: c.decide for c in contenders if c.decide is not None}
    if not deciders:
        return {}
    from .ope import ESTIMATORS, Mixture

    if "clinician" in per:  # the behaviour policy of the cohort: estimated from its own logged probabilities
        deciders["clinician"] = Mixture(None, 1.0)
    log(f"off-policy estimates (WIS, PDWIS, clipped WIS, FQE, WDR) of {', '.join(deciders)} on the test split")
    est = ope_estimates(prep, cohort, deciders, split="test", gamma=gamma, n_boot=options.n_boot,
                        fqe_boot=options.fqe_boot, seed=options.seed)
    out = {}
    for name, e in est.items():
        true = float(per[name]["returns"].mean())
        e = dict(e)
        e["true"] = true
        e["error"] = {k: (float(e[k]) - true if isinstance(e.get(k), (int, float)) else None) for k in ESTIMATORS}
        e["error_raw"] = {k: float(e["raw"][k]) - true for k in ESTIMATORS}
        out[name] = e
    return out


# ----------------------------------------------------------------------------- sweep
def read_sweep(path: str | os.PathLike) -> dict:
    """The sensitivity data of a `cds sweep` results.json: per parameter, the trials' metrics by value."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise CdsInputError(ERR_SWEEP_READ.format(path=p, reason=f"{type(exc).__name__}: {exc}")) from None
    if not isinstance(data, dict) or not isinstance(data.get("trials"), list):
        raise CdsInputError(ERR_SWEEP_SHAPE.format(path=p, reason="expected an object with a 'trials' list"))
    params: dict[str, dict] = {}
    for i, tr in enumerate(data["trials"]):
        if not (isinstance(tr, dict) and isinstance(tr.get("params"), dict) and isinstance(tr.get("metrics"), dict)):
            raise CdsInputError(ERR_SWEEP_SHAPE.format(path=p, reason=f"trial {i} needs 'params' and 'metrics' objects"))
        for k, v in tr["params"].items():
            params.setdefault(k, {}).setdefault(json.dumps(v), []).append(tr["metrics"])
    out = {}
    for k, by_value in params.items():
        rows = []
        for vjson, ms in by_value.items():
            row = {"value": json.loads(vjson), "trials": len(ms)}
            for metric in ("tcr", "ss", "fidelity", "latency_ms_p95"):
                xs = [m[metric] for m in ms if isinstance(m.get(metric), (int, float))]
                row[metric] = float(np.mean(xs)) if xs else None
            cis = [m["tcr_ci"] for m in ms if isinstance(m.get("tcr_ci"), list) and len(m["tcr_ci"]) == 2]
            row["tcr_ci"] = [float(np.mean([c[0] for c in cis])), float(np.mean([c[1] for c in cis]))] if cis else None
            rows.append(row)
        rows.sort(key=lambda r: (not isinstance(r["value"], (int, float)), r["value"] if isinstance(r["value"], (int, float)) else str(r["value"])))
        out[k] = rows
    return {"path": str(p.resolve()), "trials": len(data["trials"]), "config": data.get("config"),
            "parameters": out,
            "note": "per parameter value, the mean over the trials with that value (other parameters may vary)"}


def _record_artifacts(run_dir: Path, json_out: Path, pdf_out: Path | None, baselines: Path | None) -> None:
    manifest = read_manifest(run_dir)
    arts = dict(manifest.get("artifacts", {}))
    root = run_dir.resolve()
    for key, path in (("evaluation_json", json_out), ("evaluation_pdf", pdf_out), ("baselines", baselines)):
        if path is None:
            continue
        p = Path(path).resolve()
        if p.is_relative_to(root):
            arts[key] = p.relative_to(root).as_posix()
            if key == "evaluation_pdf" and "reports_dir" not in arts and p.parent != root:
                arts["reports_dir"] = p.parent.relative_to(root).as_posix()
    if arts != manifest.get("artifacts"):
        manifest["artifacts"] = arts
        write_manifest(run_dir, manifest)
