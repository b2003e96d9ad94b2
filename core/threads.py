"""One thread policy: a pool's tasks share its threads, so the pools inside a task do not multiply them.

The outer pools (photos in :func:`~.photowarp.warp_block`, pairs in :func:`~.dsm.build_dsm`) run
their tasks under :func:`budget`: each task may use ``threads // workers`` threads (at least one).
The inner ones (the ray casting of :class:`~.raycast.RaycastGrid`) ask :func:`inner_threads`. Outside
any pool (a script, a single photo) the budget is the machine's CPU count.
"""
from __future__ import annotations

import contextlib
import os
import threading
from collections import deque
from typing import Iterator

from .progress import CancelCheck, check_cancel

_LOCAL = threading.local()


def cpu_count() -> int:
    """CPUs this process may run on (its affinity mask where the system has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def inner_threads() -> int:
    """Threads the current task may use for work of its own."""
    return int(getattr(_LOCAL, "budget", 0) or cpu_count())


def share_of(threads: int, workers: int) -> int:
    """Each of ``workers`` tasks' share of ``threads`` threads (at least one)."""
    return max(1, int(threads) // max(1, int(workers)))


@contextlib.contextmanager
def budget(threads: int) -> Iterator[None]:
    """Run the block with ``threads`` threads for inner work (restored on leaving)."""
    old = getattr(_LOCAL, "budget", 0)
    _LOCAL.budget = max(1, int(threads))
    try:
        yield
    finally:
        _LOCAL.budget = old


def in_order(submit, items: list, window: int, cancelled: CancelCheck | None = None) -> Iterator[tuple]:
    """(item, result) of ``submit(item)`` (a future) for every item, in order, at most ``window`` in flight
    (what is kept waiting is bounded too); cancel between."""
    pending: deque = deque()
    queue = deque(items)
    try:
        while queue or pending:
            while queue and len(pending) < max(1, window):
                it = queue.popleft()
                pending.append((it, submit(it)))
            if cancelled is not None and cancelled():
                check_cancel(cancelled, "dense matching")
            it, fut = pending.popleft()
            yield it, fut.result()
    finally:
        for _, f in pending:
            f.cancel()
