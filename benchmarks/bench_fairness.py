"""Effect of `--fairness-reweight` on the audit: the same cohort and seed, trained with and without.

    python benchmarks/bench_fairness.py [--cohort synth_8000] [--seed 42] [--with-sensitive]

Trains the default hybrid twice (reports off; the audit JSON is written by training), then
tabulates, for the race attribute and the headline action classes, the model's demographic-
parity difference, equalized-odds difference and disparate impact with their 95% stay-level
bootstrap CIs and verdicts, beside the clinicians' (the same in both runs), plus the
model's survival in the simulator with its CI. ``--with-sensitive`` gives the model the
sensitive attributes as inputs (where it could learn the clinicians' group bias directly).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _results import update_section  # noqa: E402

COMMAND = "python benchmarks/bench_fairness.py"
METRICS = ("dp_difference", "eo_difference", "disparate_impact")


def _train(out: Path, cohort: str, seed: int, reweight: bool, sensitive: bool) -> Path:
    from cds.train import TrainOptions, train

    t = time.perf_counter()
    run = train(TrainOptions(cohort=cohort, seed=seed, reports=False, out=str(out), fairness_reweight=reweight,
                             include_sensitive=sensitive), progress=False)
    print(f"trained {run.name} (reweight={reweight}) in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return run


def _cell(f: dict) -> str:
    if f["value"] is None:
        return f"— {f['verdict']}"
    ci = f["ci"]
    ci_txt = f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci and ci[0] is not None else ""
    return f"{f['value']:.3f}{ci_txt} {f['verdict']}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cohort", default="synth_8000")
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--with-sensitive", action="store_true")
    ap.add_argument("--attribute", default="race")
    args = ap.parse_args()
    out = Path(tempfile.mkdtemp(prefix="bench_fairness_"))
    runs = {name: _train(out / name, args.cohort, args.seed, rw, args.with_sensitive)
            for name, rw in (("plain", False), ("reweighted", True))}
    audits = {k: json.loads((r / "audit.json").read_text()) for k, r in runs.items()}
    metrics = {k: json.loads((r / "metrics.json").read_text()) for k, r in runs.items()}
    heads = [c["name"] for c in audits["plain"]["classes"] if c["headline"]]
    rows = []
    for cls in heads:
        for m in METRICS:
            cells = []
            for k in ("plain", "reweighted"):
                f = next(x for x in audits[k]["findings"] if x["policy"] == "model" and x["attribute"] == args.attribute
                         and x["class"] == cls and x["metric"] == m)
                cells.append(_cell(f))
            c = next(x for x in audits["plain"]["findings"] if x["policy"] == "clinician"
                     and x["attribute"] == args.attribute and x["class"] == cls and x["metric"] == m)
            rows.append(f"| {cls} | {m} | {cells[0]} | {cells[1]} | {_cell(c)} |")
    surv = []
    for k in ("plain", "reweighted"):
        s = metrics[k]["survival"]["hybrid"]
        surv.append(f"{s['value']:.3f} [{s['ci'][0]:.3f}, {s['ci'][1]:.3f}]")
    w = metrics["reweighted"]["fairness_reweight"]["final_weights"]
    overall = {k: a["summary"]["overall"]["model"]["verdict"] for k, a in audits.items()}
    flag = " --with-sensitive" if args.with_sensitive else ""
    body = f"""`{COMMAND} --cohort {args.cohort} --seed {args.seed}{flag}`: the default hybrid trained twice on the same
data and seed, without and with `--fairness-reweight` (groups: {args.attribute}); test split, 1000 stay-level
bootstrap resamples. Cells: value [95% CI] verdict.

| class | metric | model | model, re-weighted | clinicians |
|---|---|---|---|---|
{chr(10).join(rows)}

Survival in the simulator: {surv[0]} without, {surv[1]} with re-weighting. Overall audit verdict of the
model: {overall['plain']} without, {overall['reweighted']} with. Final loss weights:
{', '.join(f'{g} {v:.2f}' for g, v in w.items())}.
"""
    key = "fairness_sensitive" if args.with_sensitive else "fairness"
    update_section(key, "Fairness re-weighting" + (" (sensitive inputs)" if args.with_sensitive else ""), body)
    print(body)


if __name__ == "__main__":
    main()
