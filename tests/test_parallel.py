"""Independent runs side by side (util/parallel.py): order, groups, errors, identical results."""

from __future__ import annotations

import json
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


def test_the_optimize_stage_in_processes_equals_it_in_threads(tmp_path, monkeypatch):
    """The optimize stage's runs side by side in spawned processes (as on a GPU) give the records
    of the same runs in threads (as on the CPU), bitwise, and every run's folder."""
    from baxter_jax.pipeline import experiment as ex
    from baxter_jax.pipeline import runner

    experiment = ex.from_dict(
        {
            "name": "groups",
            "task": {"n_samples": 61},
            "optimize": {
                "presets": ["strict"],
                "methods": ["ga", "cmaes"],
                "seeds": [0, 1],
                "ga": {"population_size": 12, "n_subpopulations": 2, "max_generations": 3},
                "cmaes": {"population_size": 8, "max_generations": 3},
            },
        }
    )
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "2")
    results = {}
    for kind, processes in (("threads", False), ("processes", True)):
        monkeypatch.setattr(runner, "runs_in_processes", lambda p=processes: p)
        out = tmp_path / kind
        out.mkdir()
        run = runner._Run(experiment, out, {}, False)
        runner._optimize(run)
        results[kind] = run.results
    threads, processes = results["threads"], results["processes"]
    assert list(processes["optimize_runs"]) == list(threads["optimize_runs"])  # the config's order
    for key, record in threads["optimize_runs"].items():
        other = dict(processes["optimize_runs"][key])
        assert other.pop("wall_s") > 0
        assert other == {k: v for k, v in record.items() if k != "wall_s"}, key
        best = [
            json.loads((tmp_path / kind / record["folder"] / "best.json").read_text())
            for kind in ("threads", "processes")
        ]
        for b in best:
            del b["out_dir"], b["wall_s"]
        assert best[0] == best[1], key
    assert (
        processes["optimize"]["strict"]["best_energy_J"]
        == threads["optimize"]["strict"]["best_energy_J"]
    )


def _square_unless_three(x: int) -> tuple[int, int]:  # a worker process imports it from here
    import os

    if x == 3:
        raise ValueError("three is not allowed")
    return x * x, os.getpid()


def test_groups_in_processes_keep_their_order_and_errors_are_raised():
    seen = []
    parallel.run_grouped_in_processes(
        [0, 1, 2, 4, 5], lambda x: x % 2, _square_unless_three, lambda x, r: seen.append((x, r))
    )
    assert sorted(x for x, _ in seen) == [0, 1, 2, 4, 5]
    assert all(r[0] == x * x for x, r in seen)
    pids = {x % 2: {r[1] for y, r in seen if y % 2 == x % 2} for x, _ in seen}
    assert all(len(p) == 1 for p in pids.values()) and pids[0] != pids[1]  # a process per group
    assert [x for x, _ in seen if x % 2 == 0] == [0, 2, 4]  # a group's items in order
    with pytest.raises(ValueError, match="three is not allowed") as err:
        parallel.run_grouped_in_processes(
            [1, 3, 5], lambda x: x, _square_unless_three, lambda x, r: None, workers=1
        )
    assert "in a worker process" in "".join(err.value.__notes__)
