"""Thread pipelines of the stages: work items run ahead in threads, results in order.

OpenCV's SIFT and RANSAC and NumPy's BLAS products release the GIL, so on a job's few cores
threads are enough to keep them busy. Our own threads are the parallelism: while they run, BLAS
is held to one thread (OpenBLAS's threads spin and fight the workers for the cores; demo seed 2,
320 px, 2 localize workers: 60 -> 50 s per 1000 frames).
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import cv2
from threadpoolctl import threadpool_limits


def ordered_map(fn: Callable, items: Iterable, workers: int, depth: int | None = None,
                name: str = "calyxcheck") -> Iterator[tuple[object, object]]:
    """Yield ``(item, fn(item))`` for ``item`` in ``items``, in order, with ``fn`` run by
    ``workers`` threads up to ``depth`` items ahead (default ``3 * workers``).

    ``items`` is advanced in the calling thread, so a lazy iterable (frames read from disk)
    stays lazy; an exception in ``fn`` is raised here, at its item. With ``workers`` < 2
    everything runs in the calling thread.
    """
    if workers < 2:
        for item in items:
            yield item, fn(item)
        return
    depth = 3 * workers if depth is None else max(1, int(depth))
    pending: collections.deque = collections.deque()
    it = iter(items)
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name)
    _end = object()

    def top_up() -> None:
        while len(pending) < depth:
            item = next(it, _end)
            if item is _end:
                return
            pending.append((item, pool.submit(fn, item)))

    try:
        top_up()
        while pending:
            item, fut = pending.popleft()
            top_up()
            yield item, fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def own_threads_only(opencv: bool = True):
    """Within: BLAS on one thread, and with ``opencv`` OpenCV's own parallel loops too (restored
    after), for code that runs its work in its own threads."""
    old = cv2.getNumThreads()
    if opencv:
        cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        if opencv:
            cv2.setNumThreads(old)
