"""The ``cds`` command line: argument parsing only; every command calls a plain function."""

from __future__ import annotations

import functools
import json
import sys

import click

from . import __version__
from .errors import CdsInputError


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split("\n")).strip()


def handle_errors(fn):
    """Bad input -> one line on stderr and exit code 2; nothing else is caught."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CdsInputError as exc:
            click.echo(f"error: {_one_line(exc)}", err=True)
            sys.exit(2)

    return wrapper


def echo_json(obj) -> None:
    from .io import _json_default

    click.echo(json.dumps(obj, indent=2, default=_json_default))


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cds")
def cli() -> None:
    """Explainable offline reinforcement learning for clinical decision support."""


# ----------------------------------------------------------------------------- cohort
@cli.group()
def cohort() -> None:
    """Generate, import, inspect and validate cohorts."""


@cohort.command("generate")
@click.argument("name")
@click.option("--patients", type=click.IntRange(min=1), default=None, help="Number of patients (default: from NAME, synth_<N>).")
@click.option("--seed", type=int, default=None, help="Random seed (default 42).")
@click.option("--out", "home", type=click.Path(file_okay=False), default=None, help="Cohort home folder (default: cohorts/).")
@handle_errors
def cohort_generate(name: str, patients: int | None, seed: int | None, home: str | None) -> None:
    """Generate the synthetic MIMIC-style sepsis cohort NAME (e.g. synth_8000)."""
    from .cohort.generate import generate_cohort

    path = generate_cohort(name, patients=patients, seed=seed, home=home)
    click.echo(f"cohort: {path}")


@cohort.command("info")
@click.argument("name")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output on stdout.")
@handle_errors
def cohort_info(name: str, as_json: bool) -> None:
    """Patients, stays, transitions, mortality, actions, missingness and group sizes."""
    from .cohort.info import cohort_summary, format_summary

    summary = cohort_summary(name)
    if as_json:
        echo_json(summary)
    else:
        click.echo(format_summary(summary))


@cohort.command("import")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--name", required=True, help="Name of the new cohort.")
@click.option("--format", "fmt", type=click.Choice(["transitions", "aiclinician"]), required=True)
@click.option("--descriptor", type=click.Path(dir_okay=False), default=None,
              help="TOML or JSON descriptor (required for --format transitions).")
@click.option("--out", "home", type=click.Path(file_okay=False), default=None, help="Cohort home folder (default: cohorts/).")
@handle_errors
def cohort_import(file: str, name: str, fmt: str, descriptor: str | None, home: str | None) -> None:
    """Import logged transitions or an AI Clinician MIMICtable as cohort NAME."""
    from .cohort.importers import import_cohort

    path = import_cohort(file, name=name, fmt=fmt, descriptor=descriptor, home=home)
    click.echo(f"cohort: {path}")


@cohort.command("validate")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["transitions", "aiclinician"]), required=True)
@click.option("--descriptor", type=click.Path(dir_okay=False), default=None)
@handle_errors
def cohort_validate(file: str, fmt: str, descriptor: str | None) -> None:
    """Check a file as `cohort import` would, writing nothing."""
    from .cohort.importers import validate_file

    report = validate_file(file, fmt=fmt, descriptor=descriptor)
    click.echo(f"ok: {file}: {report['stays']} stays, {report['rows']} rows, {report['features']} features, {report['n_actions']} actions")


# ----------------------------------------------------------------------------- train
@cli.command("train")
@click.option("--cohort", "cohort_name", default="synth_8000", show_default=True,
              help="Cohort name or path; a built-in synth_<N> is generated if missing.")
@click.option("--preset", type=click.Choice(["default", "paper"]), default="default", show_default=True)
@click.option("--algo", type=click.Choice(["hybrid", "ddqn", "dqn"]), default="hybrid", show_default=True)
@click.option("--seed", type=int, default=42, show_default=True)
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Gradient-step budget (default: the preset's).")
@click.option("--out", default="runs", show_default=True, type=click.Path(file_okay=False), help="Folder for run directories.")
@click.option("--resume", type=click.Path(file_okay=False, exists=True), default=None,
              help="Continue an interrupted run directory from its last checkpoint.")
@click.option("--no-reports", is_flag=True, help="Skip the PDF reports.")
@click.option("--with-sensitive", is_flag=True, help="Add the sensitive attributes to the state (off by default).")
@click.option("--no-shield", is_flag=True, help="Recommend without the safety shield.")
@click.option("--cql-alpha", type=click.FloatRange(min=0), default=None, help="Weight of a CQL-style conservative term.")
@click.option("--bcq-threshold", type=click.FloatRange(0, 1), default=None,
              help="BCQ-style constraint: allow actions with behaviour prob / max >= threshold.")
@click.option("--eval-repeats", type=click.IntRange(min=1), default=5, show_default=True,
              help="Counterfactual rollouts per test patient.")
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=2000, show_default=True,
              help="Write a checkpoint every N gradient steps.")
@handle_errors
def train_cmd(cohort_name, preset, algo, seed, steps, out, resume, no_reports, with_sensitive, no_shield,
              cql_alpha, bcq_threshold, eval_repeats, checkpoint_every) -> None:
    """Train on a cohort and write an evaluated run directory; the last line is `run: <path>`."""
    from .train import TrainOptions, train

    opts = TrainOptions(cohort=cohort_name, preset=preset, algo=algo, seed=seed, steps=steps, out=out,
                        include_sensitive=with_sensitive, shield=not no_shield, cql_alpha=cql_alpha,
                        bcq_threshold=bcq_threshold, eval_repeats=eval_repeats, reports=not no_reports,
                        checkpoint_every=checkpoint_every)
    run_dir = train(opts, resume=resume)
    click.echo(f"run: {run_dir}")


# ----------------------------------------------------------------------------- audit
@cli.command("audit")
@click.option("--run", "run", required=True, help="Run directory, or `latest`.")
@click.option("--sensitive", default=None,
              help="Comma-separated sensitive attributes (default: the cohort's, e.g. gender,age_band,race); "
                   "every pair is also audited as an intersection.")
@click.option("--policy", type=click.Choice(["model", "clinician", "both"]), default="both", show_default=True,
              help="Audit the model's recommendations, the clinicians' actions, or both side by side.")
@click.option("--json", "as_json", is_flag=True, help="Print the audit JSON on stdout.")
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="Path of the PDF (default: <run>/reports/audit.pdf); <run>/audit.json is written too.")
@handle_errors
def audit_cmd(run: str, sensitive: str | None, policy: str, as_json: bool, out: str | None) -> None:
    """Fairness audit of a run: demographic parity, equalized odds, disparate impact (with bootstrap CIs)."""
    from .fairness.run import audit_run

    result = audit_run(run, sensitive=sensitive, policy=policy, pdf_path=out)
    if as_json:
        echo_json(result.audit)
        click.echo(f"audit: {result.json_path}", err=True)
        click.echo(f"pdf: {result.pdf_path}", err=True)
    else:
        click.echo(f"audit: {result.json_path}")
        click.echo(f"pdf: {result.pdf_path}")


# ----------------------------------------------------------------------------- explain / recommend
@cli.command("explain")
@click.option("--run", "run", required=True, help="Run directory, or `latest`.")
@click.option("--stay", type=int, required=True, help="Stay id in the run's cohort.")
@click.option("--step", type=int, default=None, help="Only this step (default: every step of the stay).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output on stdout.")
@handle_errors
def explain_cmd(run: str, stay: int, step: int | None, as_json: bool) -> None:
    """Explain the recommendations for one patient: rule, attention, relevance, shield, OOD."""
    from .explain.service import explain_stay

    found = explain_stay(run, stay=stay, step=step)
    if as_json:
        echo_json(found[0].to_dict() if step is not None else [e.to_dict() for e in found])
    else:
        click.echo("\n\n".join(e.text() for e in found))


@cli.command("recommend")
@click.option("--run", "run", required=True, help="Run directory, or `latest`.")
@click.option("--input", "input_file", required=True,
              help="CSV or Parquet: stay_id, step and the feature columns.")
@click.option("--out", default=None,
              help="Output file, .parquet/.pq or .jsonl (default: JSON lines on stdout).")
@handle_errors
def recommend_cmd(run: str, input_file: str, out: str | None) -> None:
    """Recommend, with an explanation, for every row of a table of patient states."""
    from .explain.service import recommend_file, recommendation_lines

    if out is None:
        for line in recommendation_lines(run, input_file):
            click.echo(line)
    else:
        click.echo(f"recommendations: {recommend_file(run, input_file, out)}")


def main() -> None:  # console-script entry point
    cli()


if __name__ == "__main__":
    main()
