"""Atomic writes and content hashes. A killed command leaves nothing half-written."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the same folder; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path.name), suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():  # mkstemp makes 0600 files: give the result the usual umask-based mode
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")
    return Path(path)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# A folder that atomic_dir is building holds this file, locked (flock) by the writing
# process for as long as it lives: a marked folder whose lock can be taken was left by a
# killed writer and is removed by the next write into the same parent folder.
PARTIAL_MARK = ".cds-partial"
TMP_NAME_CHARS = 40  # of the target's name in the temporary name, so a legal name never grows too long


def _tmp_prefix(name: str) -> str:
    return f".{name[:TMP_NAME_CHARS]}."


def remove_stale_partials(folder: str | os.PathLike) -> list[Path]:
    """Remove the half-built folders that killed ``atomic_dir`` writers left in ``folder``.

    Only folders that cds marked (``PARTIAL_MARK`` inside, hidden ``.*.tmp`` name) and whose
    writer no longer holds the marker's lock are removed; a live writer's folder and
    anything else are left alone. Returns the removed paths.
    """
    removed = []
    try:
        candidates = [d for d in Path(folder).glob(".*.tmp") if d.is_dir() and not d.is_symlink()]
    except OSError:
        return removed
    for d in candidates:
        mark = d / PARTIAL_MARK
        try:
            fh = open(mark, "r+")
        except OSError:
            continue
        with fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:  # a live writer holds it
                continue
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Build a directory under a temporary name beside ``path``, then swap it in.

    On any error the temporary directory is removed and ``path`` is untouched. If the
    process is killed, the marked temporary folder is removed by the next ``atomic_dir``
    in the same parent folder (:func:`remove_stale_partials`). With ``overwrite=False`` an
    existing ``path`` raises ``FileExistsError`` and is kept.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(path.parent)
    tmp = Path(tempfile.mkdtemp(prefix=_tmp_prefix(path.name), suffix=".tmp", dir=path.parent))
    lock = open(tmp / PARTIAL_MARK, "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        lock.write(f"{os.getpid()} {path.name}\n")
        lock.flush()
        yield tmp
        (tmp / PARTIAL_MARK).unlink()
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700 folders
        if path.exists():
            if not overwrite:
                raise FileExistsError(path)
            old = Path(tempfile.mkdtemp(prefix=_tmp_prefix(path.name), suffix=".old", dir=path.parent))
            os.replace(path, old)  # onto the empty folder just made
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        lock.close()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
