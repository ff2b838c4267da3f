"""Model files: the online (and behaviour-cloning) weights of a learner in one safetensors
file, with its config in the safetensors metadata as JSON.

Loading refuses anything else (pickles and torch.save zips are recognised by their first
bytes and named as such), files without cds metadata, and unknown or missing tensor names
or shape/dtype mismatches, with a ``CdsLoadError`` naming the file and the problem (the checks
that need no torch live in ``model_file.py``; ``arrays.py`` loads the same files into numpy).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import torch
from safetensors.torch import save_file

from ..io import _json_default, atomic_path
from .learner import Learner, _tensors
from .model_file import (  # noqa: F401  (the errors are part of this module's interface)
    ERR_LOAD_BAD_META,
    ERR_LOAD_CORRUPT,
    ERR_LOAD_DTYPE,
    ERR_LOAD_MISSING_TENSOR,
    ERR_LOAD_NONFINITE,
    ERR_LOAD_NOT_FOUND,
    ERR_LOAD_NOT_MODEL,
    ERR_LOAD_NOT_SAFETENSORS,
    ERR_LOAD_PICKLE,
    ERR_LOAD_SHAPE,
    ERR_LOAD_UNKNOWN_TENSOR,
    FORMAT_VERSION,
    MODEL_FILE,
    MODEL_FORMAT,
    check_finite,
    check_tensors,
    dtype_name,
    model_path,
    parse_metadata,
    read_tensors,
)


class LoadedModel(NamedTuple):
    learner: Learner
    meta: dict


def save_model(path: str | os.PathLike, learner: Learner, meta: dict | None = None) -> Path:
    """Write the online (and BC) weights to ``model.safetensors`` (``path`` is a folder, or a
    file name ending in .safetensors); config, n_features, n_actions and ``meta`` go into the
    safetensors metadata as JSON. Atomic."""
    path = Path(path)
    if path.suffix != ".safetensors":
        path = path / MODEL_FILE
    tensors = {f"q.{k}": v.detach().clone().contiguous() for k, v in _tensors(learner.online)}
    if learner.bc is not None:
        tensors.update({f"bc.{k}": v.detach().clone().contiguous() for k, v in _tensors(learner.bc)})
    metadata = {
        "format": MODEL_FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(learner.config.to_dict()),
        "n_features": str(learner.n_features),
        "n_actions": str(learner.n_actions),
        "meta": json.dumps(meta or {}, default=_json_default),
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return path


def _read_safetensors(path: Path, with_metadata: bool = False):
    tensors, metadata = read_tensors(path, "pt")
    return (tensors, metadata) if with_metadata else tensors


def _assign(path: Path, expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> None:
    """Check names, shapes and dtypes, then copy ``got`` into the ``expected`` tensors."""
    check_tensors(path, {k: (tuple(t.shape), dtype_name(t.dtype)) for k, t in expected.items()},
                  {k: (tuple(t.shape), dtype_name(t.dtype)) for k, t in got.items()})
    with torch.no_grad():
        for name, dst in expected.items():
            dst.copy_(got[name])


def load_model(path: str | os.PathLike) -> LoadedModel:
    """Load a model written by ``save_model`` (a folder holding model.safetensors, or the
    file itself). Refuses pickles, non-safetensors files, files without cds metadata,
    unknown or missing tensor names and shape/dtype mismatches with a ``CdsLoadError``
    naming the file and the problem. The learner comes back in eval mode, target = online.
    Does not disturb torch's global RNG."""
    path = model_path(path)
    tensors, md = _read_safetensors(path, with_metadata=True)
    check_finite(path, next((k for k, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all()),
                            None))
    config, n_features, n_actions, meta = parse_metadata(path, md)
    with torch.random.fork_rng(devices=[]):
        learner = Learner(config, n_features, n_actions, for_training=False)
    expected = {f"q.{k}": v for k, v in _tensors(learner.online)}
    if learner.bc is not None:
        expected.update({f"bc.{k}": v for k, v in _tensors(learner.bc)})
    _assign(path, expected, tensors)
    with torch.no_grad():
        for (_, dst), (_, src) in zip(_tensors(learner.target), _tensors(learner.online)):
            dst.copy_(src)
    learner.online.eval()
    if learner.bc is not None:
        learner.bc.eval()
    return LoadedModel(learner, meta)
