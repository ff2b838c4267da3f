"""Shared test helpers."""

from pathlib import Path

from click.testing import CliRunner


def train_cli(home: Path, args: list[str]) -> tuple[Path, dict]:
    """Run `cds train ARGS --out HOME/runs` with its own cohort home; (run directory, env)."""
    from cds.cli import cli

    env = {"CDS_COHORTS": str(home / "cohorts")}
    r = CliRunner(env=env).invoke(cli, [*args, "--out", str(home / "runs")])
    assert r.exit_code == 0, r.output + str(r.exception)
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("run: "), r.output
    return Path(last[len("run: "):]), env
