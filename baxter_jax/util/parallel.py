"""Independent work side by side: groups of items in threads, items of a group in order.

A study's runs are independent, but each new program costs seconds of XLA compilation (on a GPU
most of a run's time), which runs on one host core while the others wait. XLA compiles and
executes without Python's GIL, so runs that need different programs can compile and run at the
same time in threads. Runs that share programs go into one group and run one after another, so
that the second finds the first's programs compiled instead of compiling them again beside it.

Each item computes exactly what it computes alone (the same programs on the same inputs), so
results do not depend on the number of workers. ``BAXTER_JAX_WORKERS`` sets that number (1: one
item at a time, in order); the default is the host's cores, at most :data:`MAX_WORKERS`.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Hashable, Sequence
from typing import TypeVar

__all__ = ["MAX_WORKERS", "default_workers", "run_grouped"]

T = TypeVar("T")
R = TypeVar("R")

MAX_WORKERS = 8


def default_workers(limit: int | None = MAX_WORKERS) -> int:
    """``BAXTER_JAX_WORKERS`` if set (a positive integer), else the host's cores up to ``limit``
    (None: every core; the experiment's closed loops, one C MuJoCo loop per process)."""
    text = os.environ.get("BAXTER_JAX_WORKERS", "").strip()
    if text:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise ValueError(f"BAXTER_JAX_WORKERS must be a positive integer, got {text!r}")
        return value
    cores = os.cpu_count() or 1
    return max(1, cores if limit is None else min(limit, cores))


def run_grouped(
    items: Sequence[T],
    group_of: Callable[[T], Hashable],
    fn: Callable[[T], R],
    workers: int | None = None,
) -> list[R]:
    """``[fn(item) for item in items]``, groups side by side in up to ``workers`` threads.

    Items with equal ``group_of(item)`` run one after another in their order, in one thread;
    groups are taken in the order of their first item. Results come back in the items' order.
    After an item raises, no further item starts; the running ones finish and the first error
    is raised (also a KeyboardInterrupt of the waiting thread: the threads are daemons, so the
    process can exit without waiting for them).
    """
    workers = default_workers() if workers is None else workers
    groups: dict[Hashable, list[int]] = {}
    for i, item in enumerate(items):
        groups.setdefault(group_of(item), []).append(i)
    if workers <= 1 or len(groups) <= 1:
        return [fn(item) for item in items]
    queue = list(groups.values())
    results: list[R | None] = [None] * len(items)
    errors: list[BaseException] = []
    lock, stop = threading.Lock(), threading.Event()

    def worker() -> None:
        while not stop.is_set():
            with lock:
                if not queue:
                    return
                indices = queue.pop(0)
            for i in indices:
                if stop.is_set():
                    return
                try:
                    results[i] = fn(items[i])
                except BaseException as error:  # noqa: BLE001 - re-raised in the caller
                    with lock:
                        errors.append(error)
                    stop.set()
                    return

    threads = [
        threading.Thread(target=worker, daemon=True, name=f"baxter-jax-worker-{k}")
        for k in range(min(workers, len(groups)))
    ]
    for thread in threads:
        thread.start()
    try:
        for thread in threads:
            while thread.is_alive():
                thread.join(0.2)
    except BaseException:
        stop.set()
        raise
    if errors:
        raise errors[0]
    return results  # type: ignore[return-value]
