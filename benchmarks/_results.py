"""Each benchmark script owns one section of benchmarks/RESULTS.md and rewrites only that."""

from __future__ import annotations

import os
import platform
import re
import subprocess
import time
from pathlib import Path

RESULTS = Path(__file__).with_name("RESULTS.md")
HEADER = "# Benchmark results\n\nEvery figure below was written by the script named in its section; rerun it to reproduce.\n"


def machine() -> str:
    try:
        import torch

        tv = torch.__version__
    except ImportError:  # pragma: no cover
        tv = "n/a"
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "cds"],
                           capture_output=True, text=True).stdout.strip()
    if commit and dirty:
        commit += " with uncommitted changes to cds/"
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"torch {tv}, commit {commit or 'n/a'}, {time.strftime('%Y-%m-%d')}")


def _proc_stat() -> tuple[int, int] | None:
    """(all jiffies, stolen jiffies) of the machine from /proc/stat, or None off Linux."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return sum(fields), (fields[7] if len(fields) > 7 else 0)


class CpuMeter:
    """What a timed block got from the machine: wall seconds, the CPU seconds of this
    process and of its finished child processes (``resource.getrusage``), and the share
    of the machine's CPU time the hypervisor stole meanwhile (``steal`` in /proc/stat;
    None off Linux). On a shared virtual machine a high steal share means fewer cores
    than ``os.cpu_count()`` says were really there."""

    def __enter__(self):
        import resource

        self._r = resource
        self._stat = _proc_stat()
        self._cpu = self._used()
        self._t = time.perf_counter()
        return self

    def _used(self) -> float:
        r = self._r
        return sum(u.ru_utime + u.ru_stime for u in (r.getrusage(r.RUSAGE_SELF), r.getrusage(r.RUSAGE_CHILDREN)))

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self._t
        self.cpu = self._used() - self._cpu
        end = _proc_stat()
        self.steal = None
        if self._stat and end and end[0] > self._stat[0]:
            self.steal = (end[1] - self._stat[1]) / (end[0] - self._stat[0])
        return False


def update_section(key: str, title: str, body: str) -> None:
    text = RESULTS.read_text() if RESULTS.exists() else HEADER
    start, end = f"<!-- {key}:start -->", f"<!-- {key}:end -->"
    block = f"{start}\n## {title}\n\n{body.strip()}\n\n_Machine: {machine()}_\n{end}"
    if start in text:
        text = re.sub(re.escape(start) + r".*?" + re.escape(end), lambda _: block, text, flags=re.S)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    RESULTS.write_text(text)
