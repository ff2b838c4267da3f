"""Atomic writes: all or nothing, with the usual file modes."""

import os
import stat

import pytest

from cds.io import atomic_dir, atomic_path, write_json


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_atomic_file_gets_the_umask_mode_and_failures_leave_nothing(tmp_path):
    old = os.umask(0o022)
    try:
        path = write_json(tmp_path / "a.json", {"x": 1})
        assert _mode(path) == 0o644 and path.read_text().strip().endswith("}")
        with pytest.raises(RuntimeError):
            with atomic_path(tmp_path / "b.txt") as tmp:
                tmp.write_text("half")
                raise RuntimeError("killed")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
        with atomic_dir(tmp_path / "d") as tmp:
            (tmp / "f").write_text("x")
        assert _mode(tmp_path / "d") == 0o755 and (tmp_path / "d" / "f").read_text() == "x"
    finally:
        os.umask(old)
