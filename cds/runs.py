"""The run directory: ``runs/<run_id>/`` with config, manifest, model, featurizer, metrics.

``manifest.json`` holds ``run_id``, ``cohort`` (name and sha256 of its files), ``seed``,
``config``, ``code_version``, ``timings``, ``artifacts`` (relative paths) and ``sha256``
(the digest of every artifact that is a file, recorded when the run is written). Other
commands take ``--run <path>`` or ``--run latest``; what they read of a run is checked
against ``sha256`` first (:func:`verify_artifacts`), unless inside :func:`unverified`
(``--no-verify``, for forensic reading of a damaged run).
"""

from __future__ import annotations

import contextlib
import contextvars
import importlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterable, Iterator

from . import __version__
from .errors import CdsInputError
from .io import sha256_file, write_json
from .policy import ModelPolicy
from .prepare import Featurizer

DEFAULT_RUNS = Path("runs")
ERR_NO_RUN = "run {run!r} not found: no manifest.json in {path}"
ERR_NO_RUNS = "no runs in {home}: train one with `cds train --cohort synth_8000`"
ERR_MANIFEST = "run {run}: {path} is not a cds run manifest ({reason})"
ERR_ARTIFACT_UNLISTED = "run {run}: manifest.json lists no {name!r} artifact, which this command needs"
ERR_ARTIFACT_MISSING = "run {run}: {file} is missing (the manifest lists it as the {name!r} artifact)"
ERR_ARTIFACT_HASH = (
    "run {run}: {file} does not match the sha256 recorded in manifest.json (it was changed after the run "
    "was written); retrain, or pass --no-verify to read it anyway"
)
ERR_ARTIFACT_UNHASHED = (
    "run {run}: manifest.json records no sha256 for {file}, so it cannot be verified; pass --no-verify to read it"
)
WARN_NO_HASHES = (
    "warning: run {run}: manifest.json records no sha256 of its artifacts (written by an older cds); "
    "they are read unverified"
)
MANIFEST_KEYS = ("run_id", "config", "artifacts")
_VERIFY: contextvars.ContextVar[bool] = contextvars.ContextVar("cds_verify_artifacts", default=True)
_WARNED: set[str] = set()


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
    """The run's manifest.json; anything but a cds manifest is one clear error."""
    path = Path(run_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CdsInputError(ERR_NO_RUN.format(run=str(run_dir), path=run_dir)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CdsInputError(ERR_MANIFEST.format(run=Path(run_dir).name, path=path, reason=type(exc).__name__)) from None
    reason = _manifest_problem(manifest)
    if reason:
        raise CdsInputError(ERR_MANIFEST.format(run=Path(run_dir).name, path=path, reason=reason))
    return manifest


def _manifest_problem(m) -> str | None:
    if not isinstance(m, dict):
        return f"a JSON {type(m).__name__}, not an object"
    missing = [k for k in MANIFEST_KEYS if k not in m]
    if missing:
        return "no " + ", ".join(missing)
    arts = m["artifacts"]
    if not isinstance(arts, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in arts.items()):
        return "artifacts is not a map of names to relative paths"
    if not isinstance(m.get("cohort", {}), dict) or not isinstance(m["config"], dict):
        return "cohort or config is not an object"
    if "cohort" in m and not all(isinstance(m["cohort"].get(k), str) for k in ("name", "path")):
        return "cohort has no name and path"
    hashes = m.get("sha256", {})
    if not isinstance(hashes, dict) or not all(isinstance(v, str) for v in hashes.values()):
        return "sha256 is not a map of names to digests"
    return None


def artifact_hashes(run_dir: str | os.PathLike, artifacts: dict[str, str]) -> dict[str, str]:
    """The sha256 of every artifact that is a file (folders such as checkpoint/ are skipped)."""
    run_dir = Path(run_dir)
    return {name: sha256_file(run_dir / rel) for name, rel in artifacts.items() if (run_dir / rel).is_file()}


@contextlib.contextmanager
def unverified() -> Iterator[None]:
    """Read runs without checking their artifacts' sha256 (``--no-verify``); missing files are still refused."""
    token = _VERIFY.set(False)
    try:
        yield
    finally:
        _VERIFY.reset(token)


def verify_artifacts(run_dir: str | os.PathLike, manifest: dict, names: Iterable[str]) -> dict[str, Path]:
    """The paths of the artifacts ``names``, each checked: listed in the manifest, present,
    and (unless :func:`unverified`) matching its recorded sha256. A manifest that records
    no digests at all (an older run) is read with one warning on stderr."""
    run_dir = Path(run_dir)
    run = manifest.get("run_id", run_dir.name)
    arts, hashes = manifest.get("artifacts", {}), manifest.get("sha256")
    if hashes is None and _VERIFY.get() and str(run_dir.resolve()) not in _WARNED:
        _WARNED.add(str(run_dir.resolve()))
        print(WARN_NO_HASHES.format(run=run), file=sys.stderr)
    out = {}
    for name in names:
        if name not in arts:
            raise CdsInputError(ERR_ARTIFACT_UNLISTED.format(run=run, name=name))
        path = run_dir / arts[name]
        if not path.is_file():
            raise CdsInputError(ERR_ARTIFACT_MISSING.format(run=run, file=path, name=name))
        if _VERIFY.get() and hashes is not None:
            if name not in hashes:
                raise CdsInputError(ERR_ARTIFACT_UNHASHED.format(run=run, file=path))
            if hashes[name] != sha256_file(path):
                raise CdsInputError(ERR_ARTIFACT_HASH.format(run=run, file=path))
        out[name] = path
    return out


# outputs that later commands (audit, evaluate, report) rewrite: their digests follow each rewrite
DERIVED = ("audit_json", "audit_pdf", "evaluation_json", "evaluation_pdf", "baselines", "patient_reports_index")


def write_manifest(run_dir: Path, manifest: dict) -> Path:
    """Write manifest.json atomically. A manifest with digests gets the digest of every new
    file artifact, and fresh digests of the DERIVED outputs; the trained artifacts' digests
    are never rewritten."""
    if isinstance(manifest.get("sha256"), dict):
        hashes, arts = manifest["sha256"], manifest.get("artifacts", {})
        todo = {k: rel for k, rel in arts.items() if k not in hashes or k in DERIVED}
        hashes.update(artifact_hashes(run_dir, todo))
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
                "sha256": artifact_hashes(run_dir, artifacts), "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    return write_manifest(run_dir, manifest)


#: how ``load_policy`` reads a model file: (module, function) by ``weights``
WEIGHT_LOADERS = {"torch": (".rl.model_io", "load_model"), "numpy": (".rl.arrays", "load_arrays")}


def load_policy(run_dir: Path, *, shield: bool | None = None, weights: str = "torch") -> tuple[ModelPolicy, dict]:
    """The trained policy of a run, from its safetensors model and featurizer JSON.

    ``weights``: "torch" (the learner's torch modules) or "numpy" (``cds.rl.arrays``: the same
    weights for inference and explanation, without importing torch; attention and MLP networks)."""
    manifest = read_manifest(run_dir)
    paths = verify_artifacts(run_dir, manifest, ("model", "featurizer"))
    if weights not in WEIGHT_LOADERS:
        raise ValueError(f"load_policy: invalid weights {weights!r}; valid choices: {', '.join(WEIGHT_LOADERS)}")
    module, name = WEIGHT_LOADERS[weights]
    # lazy: the torch loader imports torch (~2 s), which serving from numpy weights never needs
    model = getattr(importlib.import_module(module, __package__), name)(paths["model"])
    feat = Featurizer.load(paths["featurizer"]).check_model(model, path=paths["featurizer"])
    use_shield = manifest["config"]["train"]["shield"] if shield is None else shield
    return ModelPolicy(model.learner, feat, shield=use_shield), manifest
