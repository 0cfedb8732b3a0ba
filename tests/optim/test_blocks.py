"""Steps in blocks (``run(..., block_steps=K)``): bitwise the states and histories of one step
per dispatch, for every method, whatever K and however the blocks are cut."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from optim_problems import cut_sphere_relaxed, rastrigin, sphere_in

from baxter_jax.optim import BoxProblem, cmaes, ga, multistart, run
from baxter_jax.optim.base import host_metrics
from baxter_jax.util.compilation import count_compilations

# (module, problem factory, config, steps): GA and CMA-ES (this one across its relaxation
# restart at step 16) stop on max_steps, the multistart on its own criterion.
CASES = {
    "ga": (ga, sphere_in, ga.Config(population_size=40, max_generations=30), 23),
    "cmaes": (
        cmaes,
        cut_sphere_relaxed,
        cmaes.Config(max_generations=40, relaxed_fraction=0.4),
        23,
    ),
    "multistart": (
        multistart,
        rastrigin,
        multistart.Config(n_starts=4, n_sobol=32, n_uniform=0, iterations_per_step=2),
        40,
    ),
}
FIELDS = ("best_f", "mean_f", "n_fev", "n_gev")


def _bytes(tree) -> list[bytes]:
    return [np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(tree)]


def _step_loop(mod, key, problem, cfg, steps: int):
    """The reference: one jitted ``step`` per dispatch and its metrics, as run() did before."""
    state, records = mod.init(key, problem, cfg), []
    for _ in range(steps):
        state = mod.step(state, problem, cfg)
        records.append(host_metrics(mod.metrics(state)))
        if records[-1]["stopped"]:
            break
    return state, {k: np.array([r[k] for r in records]) for k in FIELDS}


@pytest.mark.parametrize("name", list(CASES))
def test_blocks_are_bitwise_one_step_per_dispatch(name: str) -> None:
    mod, factory, cfg, steps = CASES[name]
    problem, key = factory(), jax.random.PRNGKey(3)
    state, history = _step_loop(mod, key, problem, cfg, steps)
    # blocks of 5 (23 = 4 x 5 + 3: the last one cut by max_steps) against one step per dispatch
    out = run(mod, key, problem, cfg, max_steps=steps, block_steps=5)
    assert _bytes(out.state) == _bytes(state)
    for k in FIELDS:
        assert out.history[k].tobytes() == history[k].tobytes(), k
    assert list(out.history["step"]) == list(range(1, len(history["n_fev"]) + 1))
    if name == "multistart":
        assert out.stop == "optimizer" and len(history["n_fev"]) < steps


def test_block_stops_at_the_evaluation_cap_and_at_a_callback() -> None:
    mod, factory, cfg, _ = CASES["ga"]
    problem, key = factory(), jax.random.PRNGKey(4)
    # population 40: n_fev is 40 (initial) + 40 per generation; a cap of 250 ends generation 6,
    # inside the second block
    capped = run(mod, key, problem, cfg, max_steps=20, block_steps=5, max_evaluations=250)
    assert capped.stop == "max_evaluations" and list(capped.history["n_fev"])[-1] == 280
    state, _ = _step_loop(mod, key, problem, cfg, 6)
    assert _bytes(capped.state) == _bytes(state)
    # a callback stopping inside a block: the state is that of its step, not of the block's end
    stopped = run(
        mod, key, problem, cfg, max_steps=20, block_steps=5, callback=lambda s, st, r: s == 3
    )
    state, _ = _step_loop(mod, key, problem, cfg, 3)
    assert stopped.stop == "callback" and len(stopped.history["step"]) == 3
    assert _bytes(stopped.state) == _bytes(state)
    with pytest.raises(ValueError, match="block_steps must be an integer"):
        run(mod, key, problem, cfg, max_steps=2, block_steps=0)


def _sphere(lower: np.ndarray, upper: np.ndarray):
    """A sphere centred at 6.5 in every variable (a new function object each call), on a box."""
    return BoxProblem(lower, upper, lambda x: jnp.sum((x - 6.5) ** 2, axis=-1))


@pytest.mark.parametrize("name", list(CASES))
def test_a_new_box_reuses_the_programs_and_is_the_one_used(name):
    """Two problems that differ only in their box share every compiled optimizer program (the box
    is a traced input), and the second run is bitwise the run of the same objective compiled
    afresh: its points lie in its own box, not in the first one's."""
    module, _, config, steps = CASES[name]
    config = dataclasses.replace(config, relaxed_fraction=0.0) if name == "cmaes" else config
    lo = np.zeros(3)
    first = _sphere(lo, lo + 1.0)
    second = dataclasses.replace(first, lower=lo + 5.0, upper=lo + 7.0)  # the same fun
    fresh = _sphere(lo + 5.0, lo + 7.0)  # another function object: compiled for itself
    key = jax.random.PRNGKey(4)
    run(module, key, first, config, max_steps=steps, block_steps=8)
    with count_compilations() as compiled:
        shared = run(module, key, second, config, max_steps=steps, block_steps=8)
    assert compiled.count == 0, compiled  # every program of `first` served
    alone = run(module, key, fresh, config, max_steps=steps, block_steps=8)
    np.testing.assert_array_equal(shared.result.x, alone.result.x)
    assert shared.result.fun == alone.result.fun
    assert np.all(shared.result.x >= 5.0) and np.all(shared.result.x <= 7.0)
    assert shared.result.fun < 1e-2  # near the centre, inside the second box
    leaves = zip(jax.tree_util.tree_leaves(shared.state), jax.tree_util.tree_leaves(alone.state))
    for a, b in leaves:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
