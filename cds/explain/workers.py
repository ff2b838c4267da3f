"""Forked worker processes for batch work (``cds recommend --workers``).

:func:`forked_map` runs ``fn(shared, item)`` for every item of an iterator in worker
processes forked from this one, and yields the results in input order. ``shared`` (for
``cds recommend``, the loaded explainer) is inherited through the fork, never pickled: a
worker starts with the run already in memory. At most ``2 * workers`` items are in flight,
so a long input keeps memory bounded, and the items are drawn from the iterator only as
they are submitted, in this process: reading and validation stay here, in order. A worker
that raises fails the map (its exception is re-raised here) and the pool is stopped; a worker
that dies (killed, or out of memory) fails it with :class:`cds.errors.CdsRuntimeError`, one
line that says how it died.

:func:`keep_heap` tunes the C allocator of a process that does this batch work (the workers,
and the ``cds recommend`` command's own process): see its docstring.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from ..errors import CdsInputError, CdsRuntimeError
from ..threads import single_thread

MAX_WORKERS = 8
ERR_WORKERS = "--workers must be a whole number >= 1, got {value!r}"
ERR_WORKER_DIED = (
    "a worker process died ({how}) before it finished its part of the input, so nothing was written; "
    "rerun with --workers 1 to do the work in this process"
)
_SHARED: dict = {}  # what the forked workers inherit (set before the fork, never sent)
# glibc's mallopt() parameters (<malloc.h>) and what keep_heap() sets them to
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
HEAP_SETTINGS = {_M_MMAP_THRESHOLD: 64 << 20, _M_TRIM_THRESHOLD: 256 << 20, _M_TOP_PAD: 64 << 20}


def is_glibc() -> bool:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (ValueError, OSError, AttributeError):  # not a glibc system
        return False


def keep_heap() -> bool:
    """Have glibc's malloc keep freed memory for reuse in this process (False where the C
    library is not glibc: nothing is changed). Every chunk of a batch allocates the same large
    numpy temporaries (the explainer's activations, some tens of MB) and the records' bytes. By
    default glibc maps a block above its mmap threshold afresh and unmaps it when freed, and
    returns the top of the heap to the system once 2x that threshold is free, so each chunk
    faults its pages in again and the kernel zeroes them (tests/explain/test_serving.py counts
    the faults). Here blocks up to 64 MB come from the heap, and the heap keeps up to 256 MB
    free (64 MB of padding per growth). Process-wide and for the rest of the process:
    called by the workers and by the ``cds recommend`` command, not by the library."""
    if not is_glibc():
        return False
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is None:
        return False
    return all(mallopt(param, value) == 1 for param, value in HEAP_SETTINGS.items())


def can_fork() -> bool:
    return "fork" in mp.get_all_start_methods()


def default_workers() -> int:
    """The cores this process may run on (at most ``MAX_WORKERS``); 1 where processes
    cannot be forked (the work then stays in-process)."""
    if not can_fork():
        return 1
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, MAX_WORKERS))


def check_workers(workers: int | None) -> int:
    """``workers`` checked (None: :func:`default_workers`)."""
    workers = default_workers() if workers is None else workers
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise CdsInputError(ERR_WORKERS.format(value=workers))
    return workers


def _call(fn: Callable, item):
    return fn(_SHARED["obj"], item)


def _ready() -> None:
    """A no-op task: submitting it starts the workers (all forked at once, see forked_map)."""


def _how_they_died(processes) -> str:
    """The exit status of a pool's dead worker ``processes`` (joined), in words ("killed by
    signal 9 (SIGKILL), as by the out-of-memory killer"; "exit code 3"); "no exit status"
    where none is known."""
    for p in processes:
        p.join(timeout=5)
    codes = sorted({p.exitcode for p in processes if p.exitcode not in (None, 0)})
    if len(codes) > 1:  # the pool itself sends SIGTERM to the workers left once one died
        codes = [c for c in codes if c != -signal.SIGTERM] or codes
    words = []
    for c in codes:
        if c < 0:
            try:
                name = signal.Signals(-c).name
            except ValueError:
                name = "an unknown signal"
            words.append(f"killed by signal {-c} ({name})" + (", as by the out-of-memory killer" if -c == 9 else ""))
        else:
            words.append(f"exit code {c}")
    return "; ".join(words) or "no exit status"


def forked_map(fn: Callable, items: Iterable, *, workers: int, shared) -> Iterator:
    """``fn(shared, item)`` for every item, in ``workers`` forked processes, in input order.
    ``fn`` must be a module-level function (it is sent by name). Torch is set to one thread
    before the fork, so the workers start with one.

    A ``ProcessPoolExecutor``, not a ``multiprocessing.Pool``: ``Pool.terminate()``, which
    leaving a ``with Pool`` block calls, can hang for good when it stops workers while its
    task thread is feeding them (it did, once, when the input failed validation mid-file).
    The executor is shut down with its queued items cancelled and the running ones awaited
    (at most ``workers``), on success and on error alike."""
    _SHARED["obj"] = shared
    try:
        with single_thread():
            pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=keep_heap)
            try:
                pending: deque = deque()
                try:
                    # with fork every worker starts on the first submit: before the first item
                    # is drawn, so the children inherit no reader threads
                    pool.submit(_ready).result()
                    for item in items:
                        pending.append(pool.submit(_call, fn, item))
                        if len(pending) >= 2 * workers:
                            yield pending.popleft().result()
                    while pending:
                        yield pending.popleft().result()
                except BrokenProcessPool as exc:
                    # the future fails before the pool has reaped its workers: wait for it, then read
                    workers_seen = list((getattr(pool, "_processes", None) or {}).values())
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise CdsRuntimeError(ERR_WORKER_DIED.format(how=_how_they_died(workers_seen))) from exc
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    finally:
        _SHARED.clear()
