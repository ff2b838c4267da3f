"""What a model file must be, checked without torch: shared by ``model_io.load_model`` (torch
modules) and ``arrays.load_arrays`` (numpy, for serving).

A model file is safetensors (pickles and torch.save zips are recognised by their first bytes
and named as such) with cds metadata: format, the learner config as JSON, n_features,
n_actions and free-form meta. Its tensors must be exactly the ones the config's networks
have, with their shapes and dtypes, and finite. Every refusal is a ``CdsLoadError`` naming
the file and the problem.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Mapping

from safetensors import SafetensorError, safe_open

from ..errors import CdsLoadError
from .config import LearnerConfig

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


def model_path(path) -> Path:
    """A model folder's ``model.safetensors``, or the file itself."""
    path = Path(path)
    return path / MODEL_FILE if path.is_dir() else path


def check_safetensors_file(path: Path) -> None:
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


def read_tensors(path: Path, framework: str) -> tuple[dict, dict]:
    """(name -> tensor, metadata) of a checked safetensors file; ``framework`` "pt" or "np"."""
    check_safetensors_file(path)
    try:
        with safe_open(str(path), framework=framework) as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, RuntimeError, TypeError) as exc:  # safetensors' own parse errors
        raise CdsLoadError(ERR_LOAD_CORRUPT.format(path=path, reason=" ".join(str(exc).split()))) from None
    return tensors, metadata


def parse_metadata(path: Path, md: Mapping[str, str]) -> tuple[LearnerConfig, int, int, dict]:
    """(learner config, n_features, n_actions, meta) from a model file's metadata."""
    if md.get("format") != MODEL_FORMAT:
        raise CdsLoadError(ERR_LOAD_NOT_MODEL.format(path=path, format=md.get("format"), expected=MODEL_FORMAT))
    try:
        config = LearnerConfig.from_dict(json.loads(md["config"]))
        n_features, n_actions = int(md["n_features"]), int(md["n_actions"])
        meta = json.loads(md.get("meta", "{}"))
    except (KeyError, ValueError, TypeError) as exc:
        reason = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        raise CdsLoadError(ERR_LOAD_BAD_META.format(path=path, reason=reason)) from None
    return config, n_features, n_actions, meta


def dtype_name(dtype) -> str:
    """'float32' for torch.float32 and numpy's float32 alike."""
    return str(dtype).removeprefix("torch.")


def fmt_shape(shape) -> str:
    return str(tuple(int(s) for s in shape))


def check_tensors(path: Path, expected: Mapping[str, tuple[tuple, str]], got: Mapping[str, tuple[tuple, str]]) -> None:
    """Refuse unknown or missing names, then the first shape or dtype mismatch (by name).
    ``expected`` and ``got``: name -> (shape, :func:`dtype_name`)."""
    unknown = sorted(set(got) - set(expected))
    if unknown:
        raise CdsLoadError(ERR_LOAD_UNKNOWN_TENSOR.format(path=path, names=", ".join(unknown)))
    missing = sorted(set(expected) - set(got))
    if missing:
        raise CdsLoadError(ERR_LOAD_MISSING_TENSOR.format(path=path, names=", ".join(missing)))
    for name in sorted(expected):
        (want_shape, want_dtype), (shape, dtype) = expected[name], got[name]
        if tuple(want_shape) != tuple(shape):
            raise CdsLoadError(ERR_LOAD_SHAPE.format(path=path, name=name, got=fmt_shape(shape),
                                                     expected=fmt_shape(want_shape)))
        if want_dtype != dtype:
            raise CdsLoadError(ERR_LOAD_DTYPE.format(path=path, name=name, got=dtype, expected=want_dtype))


def check_finite(path: Path, name_of_first_nonfinite: str | None) -> None:
    if name_of_first_nonfinite is not None:
        raise CdsLoadError(ERR_LOAD_NONFINITE.format(path=path, name=name_of_first_nonfinite))
