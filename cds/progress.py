"""Progress and log lines on stderr (stdout carries results: ``run: <path>``, ``--json``).

``progress(...)`` is the one progress bar of cds, for every loop that runs longer than a few
seconds (training, patient reports, ``cds evaluate``, the vehicle commands, ``cds sweep``).
It is a tqdm bar when stderr is a terminal. When stderr is not a terminal (CI, a log file,
a pipe), it writes a plain line instead, at most every ``CDS_PROGRESS_EVERY`` seconds
(default 10) and once at the end, with no carriage returns or cursor movement::

    training: 4000/20000 (20%) 0:00:21 < 0:01:25, 187 steps/s, loss=0.0132, msbe=0.0841

``log(msg)`` writes one line to stderr.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import Any

from tqdm import tqdm

EVERY_ENV = "CDS_PROGRESS_EVERY"
DEFAULT_EVERY_S = 10.0
PLAIN_FORMAT = "{desc}: {n_fmt}/{total_fmt} ({percentage:.0f}%) {elapsed} < {remaining}, {rate_fmt}{postfix}"
PLAIN_FORMAT_NO_TOTAL = "{desc}: {n_fmt} {elapsed}, {rate_fmt}{postfix}"


def log(msg: str) -> None:
    """One line on stderr, flushed (above a bar that is being drawn on a terminal)."""
    if sys.stderr.isatty():
        tqdm.write(msg, file=sys.stderr)
        sys.stderr.flush()
    else:
        print(msg, file=sys.stderr, flush=True)


class PlainLines(tqdm):
    """tqdm that writes a whole new line per update instead of redrawing one line, and a
    last line when it closes (unless the last one already showed the final count)."""

    _shown: int | None = None
    _closing = False

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        if self._closing:
            return False
        line = (msg if msg is not None else self.__str__()).strip()
        if line:
            self.fp.write(line + "\n")
            self.fp.flush()
            self._shown = self.n
        return True

    def close(self) -> None:
        if getattr(self, "disable", True):
            return
        if self._shown != self.n:
            self._ema_dt = lambda: None  # the overall rate, as tqdm's own last line
            self.display()
        self.leave, self._closing = False, True
        super().close()


def _size(file) -> tuple[int, int] | None:
    """None when the terminal reports its size (tqdm then follows it), else (100, 20)."""
    try:
        size = os.get_terminal_size(file.fileno())
    except (AttributeError, OSError, ValueError):
        return 100, 20
    return None if size.columns > 0 and size.lines > 0 else (100, 20)


def _every_s() -> float:
    try:
        return max(0.0, float(os.environ.get(EVERY_ENV, DEFAULT_EVERY_S)))
    except ValueError:
        return DEFAULT_EVERY_S


def progress(iterable: Iterable | None = None, *, total: int | None = None, desc: str, unit: str = "it",
             enabled: bool = True, file=None) -> tqdm:
    """A progress bar over ``iterable`` (or a manual one: ``bar.update(n)``), on stderr.

    ``enabled=False`` gives a bar that draws nothing (the loop runs the same)."""
    file = sys.stderr if file is None else file
    tty = bool(getattr(file, "isatty", lambda: False)())
    if tty:
        size = _size(file)  # a terminal that reports no size (0 x 0) gets 100 x 20
        return tqdm(iterable, total=total, desc=desc, unit=unit, file=file, disable=not enabled, leave=True,
                    dynamic_ncols=size is None, ncols=size and size[0], nrows=size and size[1])
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    every = _every_s()
    return PlainLines(iterable, total=total, desc=desc, unit=unit, file=file, disable=not enabled,
                      mininterval=every, maxinterval=max(every, 1.0), miniters=1, smoothing=0,
                      bar_format=PLAIN_FORMAT if total is not None else PLAIN_FORMAT_NO_TOTAL)


class StepProgress:
    """The ``progress(step, total, info)`` callback of ``cds.rl.loop.train_offline`` as a bar:
    gradient steps, with the latest loss and MSBE beside it. ``close()`` ends it (training
    may stop before the budget)."""

    def __init__(self, *, desc: str = "training", enabled: bool = True, file=None):
        self.desc, self.enabled, self.file = desc, enabled, file
        self.bar: tqdm | None = None

    def __call__(self, step: int, total: int, info: dict[str, Any]) -> None:
        if self.bar is None:
            self.bar = progress(total=total, desc=self.desc, unit="steps", enabled=self.enabled, file=self.file)
        post = {k: f"{info[k]:.4g}" for k in ("loss", "msbe") if info.get(k) is not None}
        self.bar.set_postfix(post, refresh=False)
        self.bar.update(step - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
