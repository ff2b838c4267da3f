"""Model files: the online (and behaviour-cloning) weights of a learner in one safetensors
file, with its config in the safetensors metadata as JSON.

Loading refuses anything else (pickles and torch.save zips are recognised by their first
bytes and named as such), files without cds metadata, and unknown or missing tensor names
or shape/dtype mismatches, with a ``CdsLoadError`` naming the file and the problem.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import NamedTuple

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from ..errors import CdsLoadError
from ..io import _json_default, atomic_path
from .config import LearnerConfig
from .learner import Learner, _tensors

MODEL_FORMAT = "cds-model"
FORMAT_VERSION = "1"
MODEL_FILE = "model.safetensors"

ERR_LOAD_NOT_FOUND = "{path}: no such model file"
ERR_LOAD_NOT_SAFETENSORS = "{path}: not a .safetensors file; cds loads weights only from safetensors"
ERR_LOAD_PICKLE = "{path}: is a pickle (or torch.save) file, not safetensors; cds refuses to load pickles"
ERR_LOAD_CORRUPT = "{path}: not a valid safetensors file ({reason})"
ERR_LOAD_NOT_MODEL = "{path}: not a cds model file (metadata format is {format!r}, expected {expected!r})"
ERR_LOAD_BAD_META = "{path}: bad model metadata: {reason}"
ERR_LOAD_UNKNOWN_TENSOR = "{path}: unknown tensor name(s): {names}"
ERR_LOAD_MISSING_TENSOR = "{path}: missing tensor(s): {names}"
ERR_LOAD_SHAPE = "{path}: tensor {name!r} has shape {got} but the model expects {expected}"
ERR_LOAD_DTYPE = "{path}: tensor {name!r} has dtype {got} but the model expects {expected}"
ERR_LOAD_NONFINITE = "{path}: tensor {name!r} holds non-finite values (NaN or infinity); the weights are damaged"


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


def _check_safetensors_file(path: Path) -> None:
    """Refuse anything but a well-formed safetensors file, with a message naming the problem."""
    if not path.is_file():
        raise CdsLoadError(ERR_LOAD_NOT_FOUND.format(path=path))
    if path.suffix != ".safetensors":
        raise CdsLoadError(ERR_LOAD_NOT_SAFETENSORS.format(path=path))
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        n = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
        first = f.read(1) if 0 < n <= size - 8 else b""
    if first == b"{":
        return  # shaped like safetensors: an 8-byte header length, then a JSON header
    if (head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")) or head[
        :4
    ] == b"PK\x03\x04":
        raise CdsLoadError(ERR_LOAD_PICKLE.format(path=path))  # pickle protocol >= 2, or torch.save's zip
    if len(head) < 8:
        raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason="file too short"))
    if not 0 < n <= size - 8:
        raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason="bad header length"))
    raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason="header is not JSON"))


def _read_safetensors(path: Path, with_metadata: bool = False):
    _check_safetensors_file(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:  # safetensors' own parse errors
        raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason=" ".join(str(exc).split()))) from None
    return (tensors, metadata) if with_metadata else tensors


def _fmt_shape(shape) -> str:
    return str(tuple(int(s) for s in shape))


def _assign(path: Path, expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> None:
    """Check names, shapes and dtypes, then copy ``got`` into the ``expected`` tensors."""
    unknown = sorted(set(got) - set(expected))
    if unknown:
        raise CdsLoadError(ERR_LOAD_UNKNOWN_TENSOR.format(path=path, names=", ".join(unknown)))
    missing = sorted(set(expected) - set(got))
    if missing:
        raise CdsLoadError(ERR_LOAD_MISSING_TENSOR.format(path=path, names=", ".join(missing)))
    for name in sorted(expected):
        dst, src = expected[name], got[name]
        if tuple(dst.shape) != tuple(src.shape):
            raise CdsLoadError(
                ERR_LOAD_SHAPE.format(
                    path=path, name=name, got=_fmt_shape(src.shape), expected=_fmt_shape(dst.shape)
                )
            )
        if dst.dtype != src.dtype:
            raise CdsLoadError(ERR_LOAD_DTYPE.format(path=path, name=name, got=src.dtype, expected=dst.dtype))
    with torch.no_grad():
        for name, dst in expected.items():
            dst.copy_(got[name])


def load_model(path: str | os.PathLike) -> LoadedModel:
    """Load a model written by ``save_model`` (a folder holding model.safetensors, or the
    file itself). Refuses pickles, non-safetensors files, files without cds metadata,
    unknown or missing tensor names and shape/dtype mismatches with a ``CdsLoadError``
    naming the file and the problem. The learner comes back in eval mode, target = online.
    Does not disturb torch's global RNG."""
    path = Path(path)
    if path.is_dir():
        path = path / MODEL_FILE
    tensors, md = _read_safetensors(path, with_metadata=True)
    bad = next((k for k, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all()), None)
    if bad is not None:
        raise CdsLoadError(ERR_LOAD_NONFINITE.format(path=path, name=bad))
    if md.get("format") != MODEL_FORMAT:
        raise CdsLoadError(
            ERR_LOAD_NOT_MODEL.format(path=path, format=md.get("format"), expected=MODEL_FORMAT)
        )
    try:
        config = LearnerConfig.from_dict(json.loads(md["config"]))
        n_features, n_actions = int(md["n_features"]), int(md["n_actions"])
        meta = json.loads(md.get("meta", "{}"))
    except (KeyError, ValueError, TypeError) as exc:
        reason = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        raise CdsLoadError(ERR_LOAD_BAD_META.format(path=path, reason=reason)) from None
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
