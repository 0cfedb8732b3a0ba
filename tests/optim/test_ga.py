"""GA: MATLAB ga mechanics (elitism, migration, bounds, counting, stopping) and accuracy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from optim_problems import (
    ACTIVE_HIGH,
    ACTIVE_LOW,
    CENTER_IN,
    LOWER,
    SOLUTION_OUT,
    UPPER,
    WIDTH,
    rastrigin,
    sphere_in,
    sphere_out,
)

from baxter_jax.optim import BoxProblem, ga, run
from baxter_jax.optim.base import evaluate_scaled

CFG = ga.Config()
NO_MIGRATION = ga.Config(migration_interval=10_000)


def test_defaults_are_the_study_settings() -> None:
    assert (CFG.population_size, CFG.n_subpopulations, CFG.subpopulation_size) == (200, 4, 50)
    assert (CFG.max_generations, CFG.elite_count, CFG.migration_interval) == (140, 3, 20)
    # MATLAB: round(0.8 * 47) = 38 crossover kids, 9 mutation kids, 10 migrants (20 % of 50).
    assert (CFG.n_crossover, CFG.n_mutation, CFG.n_migrants) == (38, 9, 10)


def test_sphere_inside() -> None:
    problem = sphere_in()
    out = run(ga, jax.random.PRNGKey(0), problem, CFG, max_steps=140)
    r = out.result
    assert r.n_fev == 200 * (1 + r.n_steps)
    assert np.max(np.abs(r.x - CENTER_IN) / WIDTH) < 0.01
    assert r.fun < 1e-3  # the best of the initial population is around 1e2
    assert out.history["best_f"][0] > 50 * r.fun


def test_sphere_outside_bounds_active() -> None:
    problem = sphere_out()
    r = run(ga, jax.random.PRNGKey(1), problem, CFG, max_steps=140).result
    assert np.all((r.x >= LOWER) & (r.x <= UPPER))
    np.testing.assert_array_less(np.abs(r.x - SOLUTION_OUT)[ACTIVE_LOW] / WIDTH[ACTIVE_LOW], 0.003)
    np.testing.assert_array_less(
        np.abs(r.x - SOLUTION_OUT)[ACTIVE_HIGH] / WIDTH[ACTIVE_HIGH], 0.003
    )
    assert np.max(np.abs(r.x - SOLUTION_OUT) / WIDTH) < 0.02


def test_rastrigin_gets_close() -> None:
    problem = rastrigin()
    out = run(ga, jax.random.PRNGKey(0), problem, CFG, max_steps=140)
    assert out.history["best_f"][0] > 100
    assert out.result.fun < 3.0  # global minimum 0; within a few unit-size basins


def test_elites_survive_unchanged() -> None:
    problem = sphere_in()
    s0 = ga.init(jax.random.PRNGKey(3), problem, CFG)
    s1 = ga.step(s0, problem, CFG)  # generation 1: no migration
    for sub in range(CFG.n_subpopulations):
        order = np.argsort(np.asarray(s0.fitness[sub]), kind="stable")[: CFG.elite_count]
        elites = s1.population[sub, : CFG.elite_count]
        np.testing.assert_array_equal(elites, s0.population[sub, order])
        # Elites are re-evaluated (MATLAB counts them); batched XLA sums may differ by an ulp.
        np.testing.assert_allclose(
            s1.fitness[sub, : CFG.elite_count], s0.fitness[sub, order], rtol=1e-13
        )
    assert float(s1.best_f) <= float(s0.best_f)


def test_migration_exactly_at_interval() -> None:
    problem = sphere_in()
    interval = 3
    cfg = ga.Config(migration_interval=interval)
    state = ga.init(jax.random.PRNGKey(4), problem, cfg)
    n = cfg.n_migrants
    for gen in range(1, 2 * interval + 1):
        with_mig = ga.step(state, problem, cfg)
        without = ga.step(state, problem, NO_MIGRATION)  # same random numbers
        if gen % interval:
            np.testing.assert_array_equal(with_mig.population, without.population)
        else:
            pop, fit = np.asarray(without.population), np.asarray(without.fitness)
            expected = pop.copy()
            for dest in range(cfg.n_subpopulations):
                src = (dest - 1) % cfg.n_subpopulations
                best = np.argsort(fit[src], kind="stable")[:n]
                worst = np.argsort(fit[dest], kind="stable")[-n:]
                expected[dest, worst] = pop[src, best]
            np.testing.assert_array_equal(with_mig.population, expected)
            assert not np.array_equal(with_mig.population, without.population)
        state = with_mig


def test_individuals_stay_in_bounds() -> None:
    problem = sphere_out()
    for handling in ("reflect", "clip"):
        cfg = ga.Config(
            mutation_scale=2.0, mutation_shrink=0.0, bound_handling=handling, max_generations=20
        )
        state = ga.init(jax.random.PRNGKey(5), problem, cfg)
        lo, hi = (np.asarray(b) for b in problem.scaled_bounds())
        for _ in range(20):
            state = ga.step(state, problem, cfg)
            pop = np.asarray(state.population)
            assert np.all((pop >= lo) & (pop <= hi))
        assert ga.result(state, problem, cfg).reason == ga.REASONS[ga.MAX_GENERATIONS]


def test_one_batched_call_per_generation() -> None:
    shapes: list[tuple[int, ...]] = []

    def fun(x: jax.Array) -> jax.Array:
        shapes.append(tuple(x.shape))  # runs at trace time only
        return jnp.sum(x**2, axis=-1)

    problem = BoxProblem(-np.ones(14), np.ones(14), fun)
    state = ga.init(jax.random.PRNGKey(0), problem, CFG)
    ga.step(state, problem, CFG)
    assert shapes == [(200, 14), (200, 14)]  # init, then one call inside the jitted step


def test_stall_stop_matlab_semantics() -> None:
    problem = BoxProblem(-np.ones(14), np.ones(14), lambda x: jnp.zeros(x.shape[0]))
    cfg = ga.Config(stall_generations=7)
    out = run(ga, jax.random.PRNGKey(0), problem, cfg, max_steps=100)
    assert out.stop == "optimizer"
    assert out.result.n_steps == 7
    assert out.result.reason == ga.REASONS[ga.STALL]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"population_size": 1, "n_subpopulations": 1}, "population_size"),
        ({"population_size": 4, "n_subpopulations": 4}, "sub-population size"),
        ({"population_size": 202}, "divisible"),
        ({"elite_count": 50}, r"elite_count must be an integer in \[0, 49\], got 50"),
        ({"crossover_fraction": 1.5}, "crossover_fraction"),
        ({"mutation_shrink": -0.1}, "mutation_shrink"),
        ({"bound_handling": "wrap"}, "bound_handling must be one of"),
        ({"max_generations": 2.5}, "max_generations must be an integer"),
        ({"stall_test": "median"}, "stall_test"),
    ],
)
def test_bad_config_rejected(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ga.Config(**kwargs)


def test_unknown_option_rejected() -> None:
    with pytest.raises(ValueError, match=r"unknown .*\['popsize'\]; allowed: \['population_size'"):
        ga.Config.from_dict({"popsize": 100})
    assert ga.Config.from_dict({"population_size": 100}).subpopulation_size == 25


def test_init_is_the_op_by_op_computation_bitwise() -> None:
    """``init`` runs as two compiled programs around the batched evaluation; its state equals
    the same steps called one by one outside any jit (split, uniform, evaluate, argmin), as
    ``init`` called them before."""
    problem = sphere_in()
    key = jax.random.PRNGKey(11)
    state = ga.init(key, problem, CFG)
    key_next, k0 = jax.random.split(key)
    lower, upper = problem.scaled_bounds()
    shape = (CFG.n_subpopulations, CFG.subpopulation_size, problem.dim)
    population = np.asarray(jax.random.uniform(k0, shape, lower.dtype, lower, upper))
    fitness = np.asarray(evaluate_scaled(jnp.asarray(population.reshape(-1, problem.dim)), problem))
    np.testing.assert_array_equal(np.asarray(state.key), np.asarray(key_next))
    np.testing.assert_array_equal(np.asarray(state.population), population)
    np.testing.assert_array_equal(np.asarray(state.fitness).reshape(-1), fitness)
    i = int(np.argmin(fitness))
    assert float(state.best_f) == fitness[i]
    np.testing.assert_array_equal(np.asarray(state.best_x), population.reshape(-1, problem.dim)[i])
    assert np.isnan(np.asarray(state.best_history)[:-1]).all()
    assert float(np.asarray(state.best_history)[-1]) == fitness[i]
