"""Independent work side by side: groups of items in threads, items of a group in order.

A study's runs are independent, but each new program costs seconds of XLA compilation (on a GPU
most of a run's time), which runs on one host core while the others wait. XLA compiles and
executes without Python's GIL, so runs that need different programs can compile and run at the
same time in threads. Runs that share programs go into one group and run one after another, so
that the second finds the first's programs compiled instead of compiling them again beside it.

On a GPU the host is the bottleneck instead: tracing Python functions and reading compiled
programs from the persistent cache hold the GIL, so threads take turns at it.
:func:`run_grouped_in_processes` runs each group in a spawned process of its own instead;
:func:`processes_pay` says where that is the default.

Each item computes exactly what it computes alone (the same programs on the same inputs), so
results do not depend on the number of workers, nor on threads or processes. ``BAXTER_JAX_WORKERS`` sets that number (1: one
item at a time, in order); the default is the host's cores, at most :data:`MAX_WORKERS`.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Hashable, Sequence
from typing import Any, TypeVar

__all__ = [
    "MAX_WORKERS",
    "default_workers",
    "processes_pay",
    "run_grouped",
    "run_grouped_in_processes",
]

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


def processes_pay() -> bool:
    """Whether independent groups of JAX work should run in processes rather than threads:
    ``BAXTER_JAX_PROCESSES`` (1 or 0) if set, else where JAX's default backend is not the CPU.

    On an accelerator a run's host work (tracing, lowering, cache reads, dispatch) is most of its
    time and holds the GIL, which processes do not share. On the CPU the evaluation is, and XLA
    spreads it over the cores already: processes would only add their starts and memory.
    """
    text = os.environ.get("BAXTER_JAX_PROCESSES", "").strip()
    if text:
        if text not in ("0", "1"):
            raise ValueError(f"BAXTER_JAX_PROCESSES must be 0 or 1, got {text!r}")
        return text == "1"
    import jax

    return jax.default_backend() != "cpu"


def _groups(items: Sequence[Any], group_of: Callable[[Any], Hashable]) -> list[list[int]]:
    """The items' indices by group, groups in the order of their first item."""
    groups: dict[Hashable, list[int]] = {}
    for i, item in enumerate(items):
        groups.setdefault(group_of(item), []).append(i)
    return list(groups.values())


def _start_worker(initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    """A worker process's start: JAX takes device memory as it needs it (its default, 75 % of
    the device at the first use, would leave the caller and the other workers none)."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if initializer is not None:
        initializer(*initargs)


def _run_items(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """One group in a worker process: its items one after another."""
    return [fn(item) for item in items]


def run_grouped_in_processes(
    items: Sequence[T],
    group_of: Callable[[T], Hashable],
    fn: Callable[[T], R],
    workers: int | None = None,
    *,
    initializer: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
    on_result: Callable[[int, R], None] | None = None,
) -> list[R]:
    """:func:`run_grouped` with each group in a spawned process (up to ``workers`` at a time).

    ``fn`` and the items must pickle (``fn`` a module-level function or a ``functools.partial``
    of one); ``initializer(*initargs)`` runs first in each process (e.g. the caller's JAX
    options). A process that finishes its group takes the next one, keeping what it compiled.
    ``on_result(index, result)`` is called here for each item as its group finishes, in the
    items' order within the group. After a group raises, no further group starts; the running
    ones finish and the first error is raised.
    """
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    workers = default_workers() if workers is None else workers
    groups = _groups(items, group_of)
    results: list[R | None] = [None] * len(items)
    if not groups:
        return []
    with ProcessPoolExecutor(
        max(1, min(workers, len(groups))),
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_start_worker,
        initargs=(initializer, initargs),
    ) as pool:
        futures = {pool.submit(_run_items, fn, [items[i] for i in g]): g for g in groups}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    for i, result in zip(futures[future], future.result(), strict=True):
                        results[i] = result
                        if on_result is not None:
                            on_result(i, result)
        except BaseException:
            for future in pending:
                future.cancel()
            raise
    return results  # type: ignore[return-value]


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
    queue = _groups(items, group_of)
    if workers <= 1 or len(queue) <= 1:
        return [fn(item) for item in items]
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
        for k in range(min(workers, len(queue)))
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
