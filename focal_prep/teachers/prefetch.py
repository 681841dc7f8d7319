"""Run CPU work (decoding, preprocessing) ahead of the model on worker threads.

``prefetch(fn, items, workers)`` yields ``(item, fn(item))`` in order while ``workers`` threads
prepare the next items (up to ``ahead`` of them in flight), so an accelerator never waits for
the CPU between batches. Threads suffice: the heavy parts (PyAV decoding, PIL and OpenCV
resampling, torch ops) release the GIL. ``map_in_threads`` runs independent jobs side by side
(the cameras of an episode are decoded in parallel).
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def prefetch(fn: Callable[[T], R], items: Iterable[T], workers: int = 2, ahead: int | None = None) -> Iterator[tuple[T, R]]:
    """``(item, fn(item))`` in the items' order. ``workers`` = 0 runs ``fn`` in the caller's
    thread; otherwise up to ``ahead`` (default ``workers + 1``) items are prepared at once, which
    bounds the memory of prepared batches. An exception in ``fn`` is raised here, in order."""
    it = iter(items)
    if workers <= 0:
        for item in it:
            yield item, fn(item)
        return
    ahead = max(workers, ahead if ahead is not None else workers + 1)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="focal-prep-prefetch") as pool:
        queue: deque = deque()
        for item in it:
            queue.append((item, pool.submit(fn, item)))
            if len(queue) >= ahead:
                break
        while queue:
            item, fut = queue.popleft()
            result = fut.result()  # re-raises the worker's exception here, in order
            nxt = next(it, _END)
            if nxt is not _END:
                queue.append((nxt, pool.submit(fn, nxt)))
            yield item, result


def map_in_threads(fn: Callable[[T], R], items: Sequence[T], workers: int) -> list[R]:
    """``[fn(x) for x in items]``, with up to ``workers`` of them at once (0 or 1: serially)."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=min(workers, len(items)), thread_name_prefix="focal-prep-decode") as pool:
        return list(pool.map(fn, items))


_END = object()
