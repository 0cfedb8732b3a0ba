"""Genetic algorithm with MATLAB ``ga`` semantics (sub-populations, migration, elitism).

One generation, for each sub-population independently (MATLAB's ``stepGA``):

1. **Fitness scaling** ``fitscalingrank``: the individual of rank r (1 = best) gets raw score
   ``1/sqrt(r)``, rescaled so the expectations sum to the number of parents
   ``n_parents = 2*n_crossover + n_mutation``.
2. **Selection** ``selectionstochunif``: one uniform offset, ``n_parents`` equally spaced pointers
   on the cumulative expectation wheel; the parents are then randomly permuted.
3. **Elitism**: the ``elite_count`` best individuals are copied unchanged (rows ``0:E``).
4. **Scattered crossover** (``crossoverscattered``): ``n_crossover = round(crossover_fraction *
   (m - E))`` children (rows ``E:E+n_crossover``), each gene taken from either parent with
   probability 1/2.
5. **Mutation** (the remaining rows): Gaussian, like ``mutationgaussian``, with per-variable
   standard deviation ``mutation_scale * (1 - mutation_shrink * g / max_generations) * width``
   (``g`` = generations done, ``width`` = box width in scaled variables), then mirrored at the
   bounds (``bound_handling="reflect"``) or clipped (``"clip"``). MATLAB's default for bounded
   problems, ``mutationadaptfeasible``, is not reproduced; this is its documented substitute.

Then the whole population (all sub-populations, ``population_size`` points) is evaluated in ONE
call of ``problem.fun``; elites are re-evaluated, like MATLAB, so every generation costs
``population_size`` evaluations. **Migration** (MATLAB ``migrate``, direction ``forward``): when
the generation count is a multiple of ``migration_interval``, the best
``floor(migration_fraction * m)`` individuals of sub-population ``s`` replace the worst ones of
sub-population ``s+1`` (ring: the last feeds the first); all migrants are chosen before any
replacement. **Stopping**: ``max_generations``, or the stall test of MATLAB's
``gaisItTimeToStop``: with ``W = stall_generations`` and the best values ``b_0..b_W`` of the last
``W+1`` generations (oldest first),
``mean_i r_i <= function_tolerance`` with ``r_i = |b_{i+1} - b_i| / (|b_i| + 1)``
(``stall_test="average"``, MATLAB's default ``averageChange``), or
``sum_i 0.5**(W-1-i) * r_i / W <= function_tolerance`` (``"geometric"``, MATLAB's
``geometricWeighted``: the newest change has weight 1, older ones halve each generation). The
``+1`` in the denominator makes the change absolute near zero, relative elsewhere.

The state keeps the population as ``(n_subpopulations, m, d)`` scaled variables. ``step`` is
``ask`` (steps 1-5), the evaluation, ``tell`` (migration, best, stopping); for an objective
outside JAX, ``init(..., values=)`` takes the values of ``initial_population``. A problem's
``relaxation`` is ignored: the GA always evaluates ``problem.fun``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from .base import (
    BoxProblem,
    ConfigBase,
    Result,
    as_raw_key,
    build,
    check_choice,
    check_range,
    clean_values,
    evaluate_scaled,
    finite_mean,
    pytree_dataclass,
    reflect_into_box,
)

__all__ = [
    "Config",
    "State",
    "ask",
    "init",
    "initial_population",
    "make",
    "metrics",
    "name",
    "objective",
    "result",
    "run_block",
    "run_lanes_block",
    "step",
    "tell",
]

RUNNING, MAX_GENERATIONS, STALL = 0, 1, 2
# Hyperparameters passed to the jitted step as traced values (changing them does not recompile).
DYNAMIC = (
    "max_generations",
    "migration_interval",
    "function_tolerance",
    "mutation_scale",
    "mutation_shrink",
)
REASONS = {
    RUNNING: "running",
    MAX_GENERATIONS: "maximum number of generations reached",
    STALL: "average relative change of the best value over stall_generations generations "
    "<= function_tolerance",
}


def _round_half_up(x: float) -> int:
    """MATLAB ``round`` for non-negative numbers (0.5 rounds up, unlike Python's ``round``)."""
    return math.floor(x + 0.5)


@dataclasses.dataclass(frozen=True)
class Config(ConfigBase):
    """GA hyperparameters (defaults: the study's MATLAB settings).

    Attributes:
        population_size: total number of individuals, split evenly into sub-populations.
        n_subpopulations: number of sub-populations (islands); must divide population_size.
        max_generations: MATLAB MaxGenerations.
        elite_count: elites kept per sub-population (MATLAB default ceil(0.05 * 50) = 3).
        crossover_fraction: fraction of non-elite children made by crossover, in [0, 1].
        migration_interval: migrate every this many generations.
        migration_fraction: fraction of a sub-population that migrates, in [0, 1].
        stall_generations: MATLAB MaxStallGenerations (window W of the stall test).
        function_tolerance: MATLAB FunctionTolerance of the stall test.
        stall_test: "average" (plain mean of the relative changes) or "geometric" (weights 1/2**age).
        mutation_scale: initial mutation standard deviation as a fraction of the box width.
        mutation_shrink: linear shrink of the mutation scale, reaching (1 - shrink) at the end.
        bound_handling: "reflect" (mirror at the bounds) or "clip" mutated genes.
    """

    population_size: int = 200
    n_subpopulations: int = 4
    max_generations: int = 140
    elite_count: int = 3
    crossover_fraction: float = 0.8
    migration_interval: int = 20
    migration_fraction: float = 0.2
    stall_generations: int = 50
    function_tolerance: float = 1e-6
    stall_test: str = "average"
    mutation_scale: float = 0.1
    mutation_shrink: float = 1.0
    bound_handling: str = "reflect"

    def __post_init__(self) -> None:
        check_range("population_size", self.population_size, 2, None, integer=True)
        check_range("n_subpopulations", self.n_subpopulations, 1, None, integer=True)
        if self.population_size % self.n_subpopulations:
            raise ValueError(
                f"population_size ({self.population_size}) must be divisible by "
                f"n_subpopulations ({self.n_subpopulations})"
            )
        m = self.subpopulation_size
        if m < 2:
            raise ValueError(
                f"sub-population size population_size / n_subpopulations must be >= 2, got {m}"
            )
        check_range("max_generations", self.max_generations, 1, None, integer=True)
        check_range("elite_count", self.elite_count, 0, m - 1, integer=True)
        check_range("crossover_fraction", self.crossover_fraction, 0.0, 1.0)
        check_range("migration_interval", self.migration_interval, 1, None, integer=True)
        check_range("migration_fraction", self.migration_fraction, 0.0, 1.0)
        check_range("stall_generations", self.stall_generations, 1, None, integer=True)
        check_range("function_tolerance", self.function_tolerance, 0.0, None)
        check_choice("stall_test", self.stall_test, ("average", "geometric"))
        check_range("mutation_scale", self.mutation_scale, 0.0, None, low_open=True)
        check_range("mutation_shrink", self.mutation_shrink, 0.0, 1.0)
        check_choice("bound_handling", self.bound_handling, ("reflect", "clip"))

    @property
    def subpopulation_size(self) -> int:
        """Individuals per sub-population m."""
        return self.population_size // self.n_subpopulations

    @property
    def n_crossover(self) -> int:
        """Crossover children per sub-population."""
        m = self.subpopulation_size
        return _round_half_up(self.crossover_fraction * (m - self.elite_count))

    @property
    def n_mutation(self) -> int:
        """Mutation children per sub-population."""
        return self.subpopulation_size - self.elite_count - self.n_crossover

    @property
    def n_migrants(self) -> int:
        """Individuals leaving each sub-population at a migration (0 if a single population)."""
        if self.n_subpopulations == 1:
            return 0
        return math.floor(self.migration_fraction * self.subpopulation_size)


@pytree_dataclass
class State:
    """GA state (a pytree of arrays).

    Attributes:
        key: (2,) uint32 PRNG key.
        population: (n_subpopulations, m, d) individuals, scaled variables.
        fitness: (n_subpopulations, m) objective values (NaN stored as +inf).
        generation: () int32, generations done (0 after ``init``).
        n_fev: () int32, objective evaluations so far.
        best_x: (d,) best individual ever, scaled variables.
        best_f: () its value.
        best_history: (stall_generations + 1,) best values of the last generations, oldest
            first (NaN before they exist).
        stop_code: () int32, 0 while running (see ``REASONS``).
    """

    key: jax.Array
    population: jax.Array
    fitness: jax.Array
    generation: jax.Array
    n_fev: jax.Array
    best_x: jax.Array
    best_f: jax.Array
    best_history: jax.Array
    stop_code: jax.Array


def _best(population: jax.Array, fitness: jax.Array) -> tuple[jax.Array, jax.Array]:
    flat_f = fitness.reshape(-1)
    i = jnp.argmin(flat_f)
    return population.reshape(-1, population.shape[-1])[i], flat_f[i]


def _initial(key: jax.Array, problem: BoxProblem, config: Config) -> tuple[jax.Array, jax.Array]:
    """The state's key and the uniform initial population (S, m, d), scaled variables."""
    lower, upper = problem.scaled_bounds()
    shape = (config.n_subpopulations, config.subpopulation_size, problem.dim)
    return _uniform_population(as_raw_key(key), lower, upper, shape)


@functools.partial(jax.jit, static_argnames=("shape",))
def _uniform_population(
    key: jax.Array, lower: jax.Array, upper: jax.Array, shape: tuple[int, int, int]
) -> tuple[jax.Array, jax.Array]:
    # one program, not a dozen op-by-op ones compiled in every process
    key, k0 = jax.random.split(key)
    return key, jax.random.uniform(k0, shape, lower.dtype, lower, upper)


@functools.partial(jax.jit, static_argnames=("stall_generations",))
def _initial_best(
    population: jax.Array, f: jax.Array, stall_generations: int
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(fitness (S, m), best_x, best_f, best_history) of the evaluated initial population."""
    fitness = f.reshape(population.shape[:2])
    best_x, best_f = _best(population, fitness)
    history = jnp.full((stall_generations + 1,), jnp.nan, f.dtype).at[-1].set(best_f)
    return fitness, best_x, best_f, history


def initial_population(
    key: jax.Array, problem: BoxProblem, config: Config | None = None
) -> jax.Array:
    """The initial population x (population_size, d), ORIGINAL variables, that ``init`` uses."""
    _, population = _initial(key, problem, config or Config())
    return problem.to_original(population.reshape(-1, problem.dim))


def init(
    key: jax.Array, problem: BoxProblem, config: Config | None = None, values: Any = None
) -> State:
    """Uniform random initial population in the box, evaluated in one batched call.

    ``values``: instead of that call, the (population_size,) objective values of
    ``initial_population(key, problem, config)`` (for an objective outside JAX; NaN -> +inf).
    """
    config = config or Config()
    key, population = _initial(key, problem, config)
    flat = population.reshape(-1, problem.dim)
    f = evaluate_scaled(flat, problem) if values is None else clean_values(values, flat)
    fitness, best_x, best_f, history = _initial_best(population, f, config.stall_generations)
    return State(
        key=key,
        population=population,
        fitness=fitness,
        generation=jnp.int32(0),
        n_fev=jnp.int32(config.population_size),
        best_x=best_x,
        best_f=best_f,
        best_history=history,
        stop_code=jnp.int32(RUNNING),
    )


def _children(
    uniforms: jax.Array,
    normals: jax.Array,
    population: jax.Array,
    fitness: jax.Array,
    sigma: jax.Array,
    lower: jax.Array,
    upper: jax.Array,
    config: Config,
) -> jax.Array:
    """Next generation of one sub-population (m, d): [elites; crossover kids; mutation kids].

    ``uniforms`` (1 + n_parents + n_crossover*d,) and ``normals`` (n_mutation, d) are this
    sub-population's random numbers (drawn in two calls for the whole population: threefry
    calls are slow to compile on CPU).
    """
    m, d = population.shape
    n_elite, n_x, n_mut = config.elite_count, config.n_crossover, config.n_mutation
    n_parents = 2 * n_x + n_mut
    order = jnp.argsort(fitness, stable=True)
    raw = 1.0 / jnp.sqrt(jnp.arange(1, m + 1, dtype=population.dtype))
    expectation = jnp.zeros(m, population.dtype).at[order].set(raw * (n_parents / jnp.sum(raw)))
    wheel = jnp.cumsum(expectation) / n_parents
    pointers = (uniforms[0] + jnp.arange(n_parents)) / n_parents
    parents = jnp.minimum(jnp.searchsorted(wheel, pointers, side="right"), m - 1)
    parents = parents[jnp.argsort(uniforms[1 : 1 + n_parents])]
    elites = population[order[:n_elite]]
    first = population[parents[0 : 2 * n_x : 2]]
    second = population[parents[1 : 2 * n_x : 2]]
    mask = uniforms[1 + n_parents :].reshape(n_x, d) < 0.5
    crossover = jnp.where(mask, first, second)
    mutated = population[parents[2 * n_x :]] + sigma * normals
    if config.bound_handling == "reflect":
        mutated = reflect_into_box(mutated, lower, upper)
    else:
        mutated = jnp.clip(mutated, lower, upper)
    return jnp.concatenate([elites, crossover, mutated], axis=0)


def migrate(
    population: jax.Array, fitness: jax.Array, config: Config
) -> tuple[jax.Array, jax.Array]:
    """Forward ring migration: best ``n_migrants`` of sub-population s replace the worst of s+1.

    Shapes: population (S, m, d), fitness (S, m); returns the same shapes.
    """
    n = config.n_migrants
    if n == 0:
        return population, fitness
    m = population.shape[1]
    order = jnp.argsort(fitness, axis=1, stable=True)
    best, worst = order[:, :n], order[:, m - n :]
    migrants_x = jnp.roll(jnp.take_along_axis(population, best[..., None], axis=1), 1, axis=0)
    migrants_f = jnp.roll(jnp.take_along_axis(fitness, best, axis=1), 1, axis=0)
    rows = jnp.arange(population.shape[0])[:, None]
    return population.at[rows, worst].set(migrants_x), fitness.at[rows, worst].set(migrants_f)


def _stall_change(history: jax.Array, stall_test: str) -> jax.Array:
    """Average (or geometrically weighted) relative change of the best value over the window."""
    w = history.shape[0] - 1
    rel = jnp.abs(history[1:] - history[:-1]) / (jnp.abs(history[:-1]) + 1.0)
    if stall_test == "average":
        return jnp.mean(rel)
    weights = 0.5 ** jnp.arange(w - 1, -1, -1, dtype=history.dtype)
    return jnp.sum(weights * rel) / w


def _ask(
    state: State, hyper: dict[str, jax.Array], problem: BoxProblem, config: Config
) -> tuple[jax.Array, jax.Array]:
    """The next generation (population_size, d), scaled variables, and the state's next key."""
    lower, upper = problem.scaled_bounds()
    key, k_uniform, k_normal = jax.random.split(state.key, 3)
    n_sub, d = config.n_subpopulations, problem.dim
    n_uniform = 1 + 2 * config.n_crossover + config.n_mutation + config.n_crossover * d
    uniforms = jax.random.uniform(k_uniform, (n_sub, n_uniform), lower.dtype)
    normals = jax.random.normal(k_normal, (n_sub, config.n_mutation, d), lower.dtype)
    progress = state.generation.astype(lower.dtype) / hyper["max_generations"]
    sigma = hyper["mutation_scale"] * (1.0 - hyper["mutation_shrink"] * progress) * (upper - lower)
    children = jax.vmap(_children, in_axes=(0, 0, 0, 0, None, None, None, None))(
        uniforms, normals, state.population, state.fitness, sigma, lower, upper, config
    )
    return children.reshape(-1, d), key


def _tell(
    state: State,
    z: jax.Array,
    key: jax.Array,
    f: jax.Array,
    hyper: dict[str, jax.Array],
    problem: BoxProblem,
    config: Config,
) -> State:
    """Generation ``_ask`` gave (z (population_size, d), values f): migration, best, stopping."""
    shape = (config.n_subpopulations, config.subpopulation_size)
    children, fitness = z.reshape(shape + (problem.dim,)), f.reshape(shape)
    generation = state.generation + 1
    migrated = migrate(children, fitness, config)
    do_migrate = generation % hyper["migration_interval"] == 0
    population = jnp.where(do_migrate, migrated[0], children)
    fitness = jnp.where(do_migrate, migrated[1], fitness)
    cand_x, cand_f = _best(population, fitness)
    better = cand_f < state.best_f
    best_x = jnp.where(better, cand_x, state.best_x)
    best_f = jnp.where(better, cand_f, state.best_f)
    history = jnp.roll(state.best_history, -1).at[-1].set(best_f)
    change = _stall_change(history, config.stall_test)
    stalled = (generation >= config.stall_generations) & (change <= hyper["function_tolerance"])
    stop = jnp.where(
        generation >= hyper["max_generations"],
        MAX_GENERATIONS,
        jnp.where(stalled, STALL, RUNNING),
    ).astype(jnp.int32)
    return State(
        key=key,
        population=population,
        fitness=fitness,
        generation=generation,
        n_fev=state.n_fev + config.population_size,
        best_x=best_x,
        best_f=best_f,
        best_history=history,
        stop_code=stop,
    )


def _metrics(state: State) -> dict[str, jax.Array]:
    """History fields: best_f, mean_f (mean of the finite fitness values), n_fev, n_gev, stopped."""
    return {
        "best_f": state.best_f,
        "mean_f": finite_mean(state.fitness),
        "n_fev": state.n_fev,
        "n_gev": jnp.int32(0),
        "stopped": state.stop_code != RUNNING,
    }


def result(state: State, problem: BoxProblem, config: Config | None = None) -> Result:
    """Best individual ever (original variables) and the stopping status."""
    code = int(state.stop_code)
    return Result(
        x=problem.box_points(state.best_x),
        fun=float(state.best_f),
        n_fev=int(state.n_fev),
        n_gev=0,
        n_steps=int(state.generation),
        stopped=code != RUNNING,
        reason=REASONS[code],
    )


_METHOD = build(
    "ga",
    Config,
    init=init,
    result=result,
    metrics=_metrics,
    dynamic=DYNAMIC,
    ask=_ask,
    tell=_tell,
)
name = _METHOD.name
step, ask, tell, objective = _METHOD.step, _METHOD.ask, _METHOD.tell, _METHOD.objective
metrics, make, run_block = _METHOD.metrics, _METHOD.make, _METHOD.run_block
run_lanes_block = _METHOD.run_lanes_block
