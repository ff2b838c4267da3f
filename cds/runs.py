"""The run directory: ``runs/<run_id>/`` with config, manifest, model, featurizer, metrics.

``manifest.json`` holds ``run_id``, ``cohort`` (name and sha256 of its files), ``seed``,
``config``, ``code_version``, ``timings`` and ``artifacts`` (relative paths). Other
commands take ``--run <path>`` or ``--run latest``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from pathlib import Path

from . import __version__
from .errors import CdsInputError
from .io import write_json
from .policy import ModelPolicy
from .prepare import Featurizer
from .rl.model_io import load_model

DEFAULT_RUNS = Path("runs")
ERR_NO_RUN = "run {run!r} not found: no manifest.json in {path}"
ERR_NO_RUNS = "no runs in {home}: train one with `cds train --cohort synth_8000`"


def new_run_id(cohort: str, algo: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{stamp}-{re.sub(r'[^A-Za-z0-9_.-]', '_', cohort)}-{algo}"


def unique_run_dir(home: Path, run_id: str) -> Path:
    path, k = home / run_id, 1
    while path.exists():
        k += 1
        path = home / f"{run_id}-{k}"
    return path


def code_version() -> str:
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{__version__}+g{sha}" if sha else __version__


def resolve_run(run: str | os.PathLike, home: str | os.PathLike | None = None) -> Path:
    """A run path, or ``latest``: the most recently written run under ``home`` (default runs/)."""
    if str(run) == "latest":
        base = Path(home) if home is not None else Path(os.environ.get("CDS_RUNS", DEFAULT_RUNS))
        runs = [p for p in base.glob("*/manifest.json")] if base.exists() else []
        if not runs:
            raise CdsInputError(ERR_NO_RUNS.format(home=base))
        return max(runs, key=lambda p: p.stat().st_mtime).parent
    path = Path(run)
    if not (path / "manifest.json").exists():
        raise CdsInputError(ERR_NO_RUN.format(run=str(run), path=path))
    return path


def read_manifest(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "manifest.json").read_text())


def write_manifest(run_dir: Path, manifest: dict) -> Path:
    return write_json(Path(run_dir) / "manifest.json", manifest)


def finish_run(run_dir: Path, *, seed: int, config: dict, timings: dict[str, float], artifacts: dict[str, str],
               **fields) -> Path:
    """Write the manifest of a finished run (last: it marks the run complete) and return its path.

    The one manifest writer of both domains: ``run_id`` (the folder name), the domain's own
    ``fields`` (``cohort``; or ``domain``, ``env``, ``trainer``), ``seed``, ``config``,
    ``code_version``, ``timings`` in seconds (rounded to ms), ``artifacts`` (paths relative to the
    run directory) and ``created``."""
    run_dir = Path(run_dir)
    manifest = {"run_id": run_dir.name, **fields, "seed": seed, "config": config, "code_version": code_version(),
                "timings": {k: round(v, 3) for k, v in timings.items()}, "artifacts": artifacts,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    return write_manifest(run_dir, manifest)


def load_policy(run_dir: Path, *, shield: bool | None = None) -> tuple[ModelPolicy, dict]:
    """The trained policy of a run, from its safetensors model and featurizer JSON."""
    manifest = read_manifest(run_dir)
    model = load_model(run_dir / manifest["artifacts"]["model"])
    feat = Featurizer.load(run_dir / manifest["artifacts"]["featurizer"])
    use_shield = manifest["config"]["train"]["shield"] if shield is None else shield
    return ModelPolicy(model.learner, feat, shield=use_shield), manifest
