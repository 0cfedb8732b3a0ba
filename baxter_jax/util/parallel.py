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
from typing import Any, TypeVar

__all__ = [
    "MAX_WORKERS",
    "default_workers",
    "exit_with_parent",
    "run_grouped",
    "run_grouped_in_processes",
]

T = TypeVar("T")
R = TypeVar("R")

MAX_WORKERS = 8


def default_workers() -> int:
    """``BAXTER_JAX_WORKERS`` if set (a positive integer), else the host's cores up to 8."""
    text = os.environ.get("BAXTER_JAX_WORKERS", "").strip()
    if text:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise ValueError(f"BAXTER_JAX_WORKERS must be a positive integer, got {text!r}")
        return value
    return max(1, min(MAX_WORKERS, os.cpu_count() or 1))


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


def exit_with_parent() -> None:
    """End this process when the process that started it ends (a daemon thread waits on the
    parent's sentinel): a killed run leaves no worker writing into its results folder."""
    import multiprocessing

    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the parent has exited
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="baxter-jax-parent-watch").start()


def _group_process(fn, indices, items, initializer, initargs, messages) -> None:
    """One group in a spawned process: its items in order, each result sent as it is done."""
    import pickle
    import traceback

    exit_with_parent()
    try:
        if initializer is not None:
            initializer(*initargs)
        for i, item in zip(indices, items, strict=True):
            messages.put(("result", i, pickle.dumps(fn(item))))
    except BaseException as error:  # noqa: BLE001 - sent to the caller, which raises it
        text = traceback.format_exc()
        try:
            pickle.dumps(error)
        except Exception:  # noqa: BLE001 - an exception that does not pickle goes as text
            error = RuntimeError(f"{type(error).__name__}: {error}")
        messages.put(("error", indices[0], (error, text)))
    messages.put(("exit", indices[0], None))


def run_grouped_in_processes(
    items: Sequence[T],
    group_of: Callable[[T], Hashable],
    fn: Callable[[T], R],
    on_result: Callable[[T, R], None],
    *,
    workers: int | None = None,
    initializer: Callable[..., None] | None = None,
    initargs: tuple = (),
) -> None:
    """:func:`run_grouped` with each group in a spawned process of its own (up to ``workers``).

    For work whose host side (tracing Python functions under the GIL) is what takes the time:
    processes trace side by side. ``fn`` and ``initializer`` (run first in each process) must be
    importable module-level functions, items and results picklable. ``on_result(item, result)``
    is called here, in the calling thread, as each result arrives. After an item raises, no
    further group starts; the running ones finish, then the first error is raised with its
    traceback as a note. An interrupt stops the processes at once.
    """
    import multiprocessing
    import pickle
    import queue as queue_module

    workers = default_workers() if workers is None else workers
    groups: dict[Hashable, list[int]] = {}
    for i, item in enumerate(items):
        groups.setdefault(group_of(item), []).append(i)
    todo = list(groups.values())
    context = multiprocessing.get_context("spawn")
    messages = context.Queue()
    running: dict[int, Any] = {}  # first index of a group -> its process
    failures: list[tuple[BaseException, str]] = []
    try:
        while todo or running:
            while todo and not failures and len(running) < max(1, workers):
                indices = todo.pop(0)
                process = context.Process(
                    target=_group_process,
                    args=(
                        fn,
                        indices,
                        [items[i] for i in indices],
                        initializer,
                        initargs,
                        messages,
                    ),
                    name="baxter-jax-group",
                )
                process.start()
                running[indices[0]] = process
            if not running:
                break
            try:
                kind, i, payload = messages.get(timeout=0.5)
            except queue_module.Empty:
                for first, process in list(running.items()):
                    if process.exitcode not in (None, 0):  # killed, or out of memory
                        process.join()
                        del running[first]
                        failures.append(
                            (
                                RuntimeError(
                                    f"a worker process exited with code {process.exitcode}"
                                ),
                                "",
                            )
                        )
                continue
            if kind == "result":
                on_result(items[i], pickle.loads(payload))
            elif kind == "error":
                failures.append(payload)
            else:
                running.pop(i).join()
    except BaseException:
        for process in running.values():
            process.terminate()
        for process in running.values():
            process.join()
        raise
    finally:
        messages.close()
    if failures:
        error, text = failures[0]
        if text:
            error.add_note(f"in a worker process:\n{text.rstrip()}")
        raise error
