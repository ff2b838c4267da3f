"""The vehicle domain on highway-fast-v0: training time, TCR/SS/ER/return/speed against the
peers, robustness to sensor noise and explanation latency. Owns the ``vehicle`` section of
benchmarks/RESULTS.md.

    python benchmarks/bench_vehicle.py --train                # train hybrid + the SB3 peer (+ --baselines)
    python benchmarks/bench_vehicle.py --runs R1 R2 ...       # evaluate existing vehicle runs

Trained runs go to --out (default /tmp/cds-vehicle-bench). The peers run in this script on
the same evaluation episodes (seeds 100000 + k) as the hybrid.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import update_section  # noqa: E402

from cds.vehicle.config import vehicle_preset  # noqa: E402
from cds.vehicle.env import make_env  # noqa: E402
from cds.vehicle.evaluate import compare  # noqa: E402


def env_speed(steps: int = 200, seed: int = 0, fast: bool = True) -> dict:
    """Environment steps/s (wall) and CPU ms per step of highway-fast-v0 (random actions,
    resets included); ``fast=False``: plain highway-env (no FastKinematics / FastRoad)."""
    env = make_env(vehicle_preset(), fast=fast)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(5)))
        if term or trunc:
            env.reset()
    dt, dc = time.perf_counter() - t, time.process_time() - c
    env.close()
    return {"steps_per_s": steps / dt, "cpu_ms": 1e3 * dc / steps}


def explanation_latency(run: str, n: int = 500) -> dict:
    """Per-state latency of recommendation + explanation (one state per call), on states
    visited in evaluation episodes."""
    from cds.vehicle.evaluate import episode_seed
    from cds.vehicle.explain import VehicleExplainer

    ex = VehicleExplainer.from_run(run)
    env = make_env(vehicle_preset())
    states = []
    k = 0
    while len(states) < n:
        obs, _ = env.reset(seed=episode_seed(k))
        done = False
        while not done and len(states) < n:
            states.append(obs)
            a = ex.explain(obs[None])[0].action
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
        k += 1
    env.close()
    lat, cpu = [], []
    for s in states:
        t, c = time.perf_counter(), time.process_time()
        ex.explain(s[None])
        cpu.append((time.process_time() - c) * 1e3)
        lat.append((time.perf_counter() - t) * 1e3)
    lat, cpu = np.asarray(lat), np.asarray(cpu)
    return {"n": n, "p50_ms": float(np.median(lat)), "p95_ms": float(np.percentile(lat, 95)),
            "cpu_p50_ms": float(np.median(cpu)), "cpu_p95_ms": float(np.percentile(cpu, 95))}


def _run_info(run: str) -> dict:
    m = json.loads((Path(run) / "manifest.json").read_text())
    metrics = json.loads((Path(run) / "metrics.json").read_text())
    return {"name": "sb3_dqn" if m.get("trainer") == "stable-baselines3" else m["config"]["vehicle"]["learner"]["algo"],
            "steps": metrics["train"].get("env_steps"), "wall_s": metrics["train"].get("wall_s"),
            "cpu_s": metrics["train"].get("cpu_s"),
            "run": run}


TUNE_START = 50_000  # tuning episodes: seeds 150000 + k, disjoint from the evaluation's 100000 + k (k < 50000)
TECHNIQUES = {  # name: (unsafe_penalty, safety_cost) of the shielded hybrid
    "shield only": (0.0, 0.0),
    "shield + punishment": (1.0, 0.0),
    "shield + punishment + safety cost 0.5": (1.0, 0.5),
}


def techniques(steps: int, episodes: int, out: str, workers: int, seed: int = 7) -> list[str]:
    """Train the hybrid with each of ``TECHNIQUES`` for ``steps`` environment steps and score it
    on ``episodes`` tuning episodes, with its shield and without it (the network alone)."""
    from cds.vehicle.evaluate import metrics, run_episodes
    from cds.vehicle.policies import run_config
    from cds.vehicle.train import train_run

    rows = []
    for name, (penalty, cost) in TECHNIQUES.items():
        run = train_run(algo="hybrid", steps=steps, seed=seed, out=out, unsafe_penalty=penalty, safety_cost=cost,
                        progress=False)
        manifest = json.loads((run / "manifest.json").read_text())
        cfg = run_config(manifest)
        shielded = metrics(run_episodes(("run", str(run), False), cfg, episodes, workers=workers, start=TUNE_START))
        alone = metrics(run_episodes(("run", str(run), False, False), cfg, episodes, workers=workers,
                                     start=TUNE_START))
        rows.append((name, manifest["timings"]["train_s"], shielded, alone))
        print(f"{name}: shielded TCR {shielded['tcr']:.3f}, alone TCR {alone['tcr']:.3f}, "
              f"overrides {shielded['shield_overrides']:.3f}", file=sys.stderr, flush=True)
    lines = [f"Hybrid trained for {steps:,} environment steps (seed {seed}) with each technique, scored on {episodes} "
             f"tuning episodes (seeds {100_000 + TUNE_START} + k, disjoint from the evaluation's 100000 + k).", "",
             "| technique | training | TCR | SS | return | shield overrides | network alone: TCR | SS | return |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, train_s, m, a in rows:
        lines.append(f"| {name} | {train_s / 60:.1f} min | {m['tcr']:.3f} | {m['ss']:.3f} | {m['return']:.2f} | "
                     f"{m['shield_overrides']:.3f} | {a['tcr']:.3f} | {a['ss']:.3f} | {a['return']:.2f} |")
    return lines


def _ci(ci) -> str:
    return f"{ci[0]:.3f}–{ci[1]:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="*", default=[])
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--baselines", action="store_true", help="also train our ddqn and dqn")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--out", default="/tmp/cds-vehicle-bench")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--noise", default="0,0.05,0.1,0.2")
    ap.add_argument("--noise-episodes", type=int, default=None)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--note", default="", help="a line on the conditions (e.g. how loaded the machine was)")
    ap.add_argument("--techniques", type=int, default=None, metavar="STEPS",
                    help="compare the hybrid's safety techniques at this budget (section vehicle-techniques)")
    ap.add_argument("--tune-episodes", type=int, default=100)
    ap.add_argument("--eval-baselines", default="random,idm", help="baselines evaluated with the runs ('' for none)")
    args = ap.parse_args()

    if args.techniques:
        lines = [f"`python benchmarks/bench_vehicle.py {' '.join(sys.argv[1:])}`", ""]
        if args.note:
            lines += [args.note, ""]
        lines += techniques(args.techniques, args.tune_episodes, args.out, args.workers)
        update_section("vehicle-techniques", "Vehicle domain: the hybrid's safety techniques at a small budget",
                       "\n".join(lines))
        return

    speed, plain = env_speed(), env_speed(fast=False)
    runs = list(args.runs)
    if args.train:
        from cds.vehicle.policies import train_sb3_run
        from cds.vehicle.train import train_run

        runs.append(str(train_run(algo="hybrid", steps=args.steps, out=args.out)))
        if args.baselines:
            for algo in ("ddqn", "dqn"):
                runs.append(str(train_run(algo=algo, steps=args.steps, out=args.out)))
        runs.append(str(train_sb3_run(steps=args.steps, out=args.out)))
    infos = [_run_info(r) for r in runs]
    levels = [float(x) for x in args.noise.split(",")]
    t = time.perf_counter()
    res = compare(runs, episodes=args.episodes, noise_levels=levels, noise_episodes=args.noise_episodes,
                  workers=args.workers, baselines=tuple(b for b in args.eval_baselines.split(",") if b),
                  progress=lambda m: print(m, file=sys.stderr, flush=True))
    eval_s = time.perf_counter() - t
    hybrid = next((i["run"] for i in infos if i["name"] == "hybrid"), None)
    lat = explanation_latency(hybrid) if hybrid else None
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "bench_vehicle.json").write_text(json.dumps({"compare": res, "latency": lat, "runs": infos,
                                                                  "env_speed": speed, "env_speed_plain": plain}, indent=1))

    cmd = "python benchmarks/bench_vehicle.py " + " ".join(sys.argv[1:])
    lines = [f"`{cmd}`", ""]
    if args.note:
        lines += [args.note, ""]
    lines += [f"highway-fast-v0 ran at **{speed['steps_per_s']:.1f} environment steps/s** in this process "
              f"(random actions, resets included, 200 steps): {speed['cpu_ms']:.1f} ms of CPU per step, against "
              f"{plain['cpu_ms']:.1f} ms for plain highway-env (`make_env(fast=False)`: without FastKinematics "
              "and FastRoad).", ""]
    lines += ["| run | env steps | training wall time | training CPU time |", "|---|---:|---:|---:|"]
    for i in infos:
        cpu = f"{i['cpu_s'] / 60:.1f} min" if i.get("cpu_s") else "—"
        lines.append(f"| {i['name']} | {i['steps']:,} | {i['wall_s'] / 60:.1f} min | {cpu} |")
    lines += ["", f"Evaluation: {res['episodes']} episodes per policy (seeds 100000 + k, the same for every policy), "
              f"{res['workers']} worker process(es); "
              f"SS counts steps with THW ≥ {res['thresholds']['thw_s']:g} s and TTC ≥ {res['thresholds']['ttc_s']:g} s; "
              f"95% CIs Wilson (rates) and t (means). Evaluation took {eval_s / 60:.1f} min.", "",
              "| policy | TCR | 95% CI | SS | ER (per action) | return | 95% CI | speed m/s | shield overrides | "
              "latency P50 / P95 ms | TCR counts vs sb3_dqn |",
              "|---|---:|---|---:|---:|---:|---|---:|---:|---:|---|"]
    for name, m in res["policies"].items():
        counts = {None: "—", True: "yes", False: "no (return or speed below the peer)"}[m["tcr_counts"]]
        lines.append(f"| {name} | {m['tcr']:.3f} | {_ci(m['ci']['tcr'])} | {m['ss']:.3f} | {m['er']:.4f} | "
                     f"{m['return']:.2f} | {_ci(m['ci']['return'])} | {m['speed']:.2f} | {m['shield_overrides']:.3f} | "
                     f"{m['latency_ms']['p50']:.2f} / {m['latency_ms']['p95']:.2f} | {counts} |")
    if res.get("network_alone"):
        lines += ["", "The network and the shield apart: each shielded run's own network driving without the shield "
                  "(`NAME_no_shield`, same weights and episodes), and the steps where the shield overrode the network, "
                  "by the rule the network's first choice broke and by what it wanted.", "",
                  "| run | with shield: TCR | network alone: TCR | SS | return | overrides (share of steps) | "
                  "overridden steps by rule | the network wanted |", "|---|---:|---:|---:|---:|---:|---|---|"]
        for name, alone_name in res["network_alone"].items():
            m, a = res["policies"][name], res["policies"][alone_name]
            sh = m["shield"]
            rules = ", ".join(f"{k} {v}" for k, v in sh["by_rule"].items() if v) or "—"
            wanted = ", ".join(f"{k} {v}" for k, v in sh["network_wanted"].items() if v) or "—"
            lines.append(f"| {name} | {m['tcr']:.3f} | {a['tcr']:.3f} | {a['ss']:.3f} | {a['return']:.2f} | "
                         f"{sh['overridden_steps']:,} ({m['shield_overrides']:.3f}) | {rules} | {wanted} |")
    if len(res["noise"]) > 1:
        lv = list(res["noise"])
        lines += ["", f"Sensor noise (relative, multiplicative on x, y, vx, vy; {res['noise_episodes']} episodes per "
                  "level > 0): TCR / mean return", "", "| policy | " + " | ".join(f"noise {x}" for x in lv) + " |",
                  "|---|" + "---:|" * len(lv)]
        for name in res["noise"]["0"]:
            cells = [f"{res['noise'][x][name]['tcr']:.3f} / {res['noise'][x][name]['return']:.2f}" for x in lv]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if lat:
        lines += ["", f"Recommendation + explanation (rule, ego attention, LRP) of one state per call, {lat['n']} "
                  f"states from evaluation episodes: wall time P50 {lat['p50_ms']:.2f} ms, **P95 {lat['p95_ms']:.2f} ms** "
                  f"(target ≤ 5 ms: **{'met' if lat['p95_ms'] <= 5 else 'not met'}**); CPU time of the same calls "
                  f"P50 {lat['cpu_p50_ms']:.2f} ms, P95 {lat['cpu_p95_ms']:.2f} ms (the gap to the wall time is the "
                  "process waiting for a core on the shared machine)."]
    h = res["policies"].get("hybrid")
    p = res["policies"].get("sb3_dqn")
    alone = res["policies"].get("hybrid_no_shield")
    goals = []
    if h:
        goals.append(f"hybrid TCR ≥ 0.95: **{'met' if h['tcr'] >= 0.95 else 'not met'}** ({h['tcr']:.3f})")
        goals.append(f"shield overrides ≤ 5 % of steps: **{'met' if h['shield_overrides'] <= 0.05 else 'not met'}** "
                     f"({100 * h['shield_overrides']:.1f} %)")
    if alone:
        goals.append(f"network alone TCR ≥ 0.85: **{'met' if alone['tcr'] >= 0.85 else 'not met'}** "
                     f"({alone['tcr']:.3f})")
    if h and p:
        ok = h["ss"] >= p["ss"] and h["return"] >= p["return"]
        goals.append(f"hybrid SS and return ≥ SB3 DQN's: **{'met' if ok else 'not met'}** (SS {h['ss']:.3f} vs "
                     f"{p['ss']:.3f}, return {h['return']:.2f} vs {p['return']:.2f})")
    elif h:
        goals.append("hybrid SS and return ≥ SB3 DQN's: **not measured** (no sb3_dqn run in this evaluation)")
    n_eval = sum(m["n_episodes"] for m in res["policies"].values())
    noisy = [x for x in res["noise"] if x != "0"]
    extra = f", plus {res['noise_episodes']} per noise level > 0 and run" if noisy else ""
    if res["episodes"] >= 1000:
        goals.append(f"evaluation of 1,000 episodes ≤ 15 min: **{'met' if eval_s <= 900 else 'not met'}** "
                     f"({eval_s / 60:.1f} min for {n_eval:,} episodes in all{extra})")
    else:
        goals.append(f"evaluation of 1,000 episodes ≤ 15 min: **not measured** ({eval_s / 60:.1f} min for "
                     f"{n_eval:,} episodes in all{extra})")
    if goals:
        lines += ["", f"Goals, on these {res['episodes']:,} episodes per policy: " + "; ".join(goals) + "."]
    update_section("vehicle", "Vehicle domain: highway-fast-v0", "\n".join(lines))
    print(json.dumps({"latency": lat, "policies": {k: {x: v[x] for x in ("tcr", "ss", "er", "return", "speed")}
                                                   for k, v in res["policies"].items()}}, indent=1))


if __name__ == "__main__":
    main()
