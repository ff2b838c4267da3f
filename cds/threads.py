"""Torch's thread count for a block of work: ``with single_thread(): ...``.

The networks here are small (batch-64 updates, batched explanations, vectorised rollouts):
on a CPU they run fastest on one intra-op thread, and two threads made the explanation step
of a small run 8x slower on a busy 2-core machine. Worker processes, where used, have the
other cores.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(1)``; the previous count is restored after,
    also when the block raises. Without torch imported (serving from numpy weights) there is
    nothing to set."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
