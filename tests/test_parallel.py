"""Independent runs side by side (util/parallel.py): order, groups, errors, identical results."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from baxter_jax import Evaluator, Task
from baxter_jax.studies.optimization import optimize, program_group
from baxter_jax.util import parallel


def test_groups_run_in_order_side_by_side_and_results_keep_the_items_order():
    seen: list[tuple[str, int, str]] = []
    lock = threading.Lock()

    def fn(item):
        group, i = item
        time.sleep(0.05)
        with lock:
            seen.append((group, i, threading.current_thread().name))
        return f"{group}{i}"

    items = [("a", 0), ("b", 0), ("a", 1), ("c", 0), ("b", 1), ("a", 2)]
    out = parallel.run_grouped(items, lambda it: it[0], fn, workers=3)
    assert out == ["a0", "b0", "a1", "c0", "b1", "a2"]
    for group in "abc":
        mine = [(i, name) for g, i, name in seen if g == group]
        assert [i for i, _ in mine] == sorted(i for i, _ in mine)  # a group keeps its order
        assert len({name for _, name in mine}) == 1  # in one thread
    assert len({name for *_, name in seen}) == 3  # the groups side by side


def test_an_error_stops_new_items_and_is_raised():
    ran: list[int] = []

    def fn(i):
        ran.append(i)
        if i == 1:
            raise RuntimeError("item 1 failed")
        return i

    with pytest.raises(RuntimeError, match="item 1 failed"):
        parallel.run_grouped([0, 1, 2, 3], lambda i: "one group", fn, workers=4)
    assert ran == [0, 1]
    with pytest.raises(RuntimeError, match="item 1 failed"):
        parallel.run_grouped([0, 1, 2, 3], lambda i: i % 2, fn, workers=2)


def test_the_number_of_workers_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "3")
    assert parallel.default_workers() == 3
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv("BAXTER_JAX_WORKERS", bad)
        with pytest.raises(
            ValueError, match=f"BAXTER_JAX_WORKERS must be a positive integer, got '{bad}'"
        ):
            parallel.default_workers()
    monkeypatch.delenv("BAXTER_JAX_WORKERS")
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 16)
    assert parallel.default_workers() == parallel.MAX_WORKERS == 8  # threads, stage processes
    assert parallel.default_workers(limit=None) == 16  # the closed loops: every core
    assert parallel.default_workers(limit=4) == 4


def test_runs_side_by_side_equal_the_same_runs_one_at_a_time():
    """Two optimizations with different programs, in two threads, then again one after the other
    (the programs compiled in the threads are reused): bitwise the same results. The runner's
    optimize stage groups its runs this way."""
    ev = Evaluator(Task(n_samples=301), dtype="float32")
    small = {
        "ga": {"population_size": 20, "n_subpopulations": 2, "max_generations": 4},
        "cmaes": {"population_size": 10, "max_generations": 4},
    }
    units = [("strict", "ga", 0), ("paper", "cmaes", 1), ("strict", "ga", 1)]
    groups = {u: program_group(u[1], u[0], ev) for u in units}
    assert groups[units[0]] == groups[units[2]] != groups[units[1]]

    def one(unit):
        preset, method, seed = unit
        return optimize(method, preset, seed, options=small[method], evaluator=ev, progress=False)

    together = parallel.run_grouped(units, groups.__getitem__, one, workers=2)
    alone = [one(u) for u in units]
    for a, b in zip(together, alone, strict=True):
        assert a["best_energy_J"] == b["best_energy_J"]
        np.testing.assert_array_equal(a["B"], b["B"])
        np.testing.assert_array_equal(a["C"], b["C"])
        assert a["evaluations"] == b["evaluations"]
