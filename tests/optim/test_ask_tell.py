"""ask/tell: a host loop with a NumPy objective gives bitwise the fused ``step``'s states (CPU).

The fused ``step`` evaluates the same NumPy function through ``jax.pure_callback`` (XLA's float64
division and fused multiply-adds round differently from NumPy, so a jnp twin is not bitwise
NumPy's); what is compared is the optimizer's arithmetic around the objective.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from optim_problems import CENTER_IN, CUT, FRACTIONS_IN, LOWER, SCALE, UPPER, WIDTH

from baxter_jax.optim import BoxProblem, cmaes, ga, run

pytestmark = pytest.mark.skipif(
    jax.default_backend() != "cpu", reason="bitwise agreement of two XLA programs: CPU only"
)


def sphere(x: np.ndarray) -> np.ndarray:
    """The scaled sphere at CENTER_IN, NaN where x_0 is in the top fifth of its range."""
    f = np.sum(((x - CENTER_IN) * (SCALE / 100.0)) ** 2, axis=-1)
    return np.where(x[:, 0] > LOWER[0] + 0.8 * WIDTH[0], np.nan, f)


def energy(x: np.ndarray) -> np.ndarray:
    """sum((box fraction - FRACTIONS_IN)**2): the relaxation of ``penalized``."""
    return np.sum(((x - LOWER) / WIDTH - FRACTIONS_IN) ** 2, axis=-1)


def penalized(x: np.ndarray) -> np.ndarray:
    """``energy`` plus the exact penalty of the cut t_0 + t_1 >= CUT (as optim_problems)."""
    t = (x - LOWER) / WIDTH
    v = np.maximum(0.0, (CUT - t[:, 0] - t[:, 1]) / CUT)
    return energy(x) + 100.0 * (v + v * v)


def _through_callback(fun):
    """``fun`` (n, d) -> (n,) float64 as a JAX function (a host callback, for the fused step).

    The callback's array may have another memory layout, which changes NumPy's summation order:
    it is made C-contiguous, as the host loop's arrays are.
    """

    def host(x: np.ndarray) -> np.ndarray:
        return fun(np.ascontiguousarray(x))

    def wrapped(x: jax.Array) -> jax.Array:
        out = jax.ShapeDtypeStruct(x.shape[:1], jnp.float64)
        return jax.pure_callback(host, out, x, vmap_method="sequential")

    wrapped.host = fun
    return wrapped


@functools.cache
def sphere_problem() -> BoxProblem:
    return BoxProblem(LOWER, UPPER, _through_callback(sphere), scale=SCALE)


@functools.cache
def cut_problem() -> BoxProblem:
    relaxation = BoxProblem(LOWER, UPPER, _through_callback(energy), scale=SCALE)
    return BoxProblem(
        LOWER, UPPER, _through_callback(penalized), scale=SCALE, relaxation=relaxation
    )


def host_fun(problem: BoxProblem):
    """The NumPy objective (n, 14) -> (n,) float64 of ``problem``: what a host loop evaluates."""
    return problem.fun.host


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.asarray(x).dtype == np.asarray(y).dtype
        and np.asarray(x).shape == np.asarray(y).shape
        and np.asarray(x).tobytes() == np.asarray(y).tobytes()
        for x, y in zip(la, lb)
    )


def _host_loop(mod, state, problem, cfg, generations: int, phases: list[int] | None = None):
    """``generations`` rounds of ask -> NumPy evaluation -> tell."""
    for _ in range(generations):
        state, x = mod.ask(state, problem, cfg)
        x = np.ascontiguousarray(x)
        assert x.shape[1] == problem.dim and np.all((x >= LOWER) & (x <= UPPER))
        target = mod.objective(state, problem)
        if phases is not None:
            phases.append(0 if target is problem.relaxation else 1)
        state = mod.tell(state, x, host_fun(target)(x), problem, cfg)
    return state


def test_nan_region_is_sampled() -> None:
    x = np.asarray(ga.initial_population(jax.random.PRNGKey(1), sphere_problem()))
    f = host_fun(sphere_problem())(x)
    assert np.any(np.isnan(f)) and np.any(np.isfinite(f))


GA_CASES = {
    "default": ga.Config(max_generations=30),
    "migration-clip": ga.Config(
        max_generations=30, migration_interval=4, bound_handling="clip", stall_test="geometric"
    ),
}


@pytest.mark.parametrize("name", list(GA_CASES))
def test_ga_ask_tell_equals_step(name: str) -> None:
    cfg, problem, key = GA_CASES[name], sphere_problem(), jax.random.PRNGKey(1)
    fused = run(ga, key, problem, cfg, max_steps=12).state
    x0 = np.ascontiguousarray(ga.initial_population(key, problem, cfg))
    state = ga.init(key, problem, cfg, values=host_fun(problem)(x0))
    assert _leaves_equal(state, ga.init(key, problem, cfg))
    state = _host_loop(ga, state, problem, cfg, 12)
    assert _leaves_equal(state, fused)
    assert np.isfinite(float(state.best_f))
    np.testing.assert_array_equal(ga.result(state, problem, cfg).x, ga.result(fused, problem).x)


CMAES_CASES = {
    "transform": (sphere_problem, cmaes.Config(), 40),
    "clip-restart": (
        sphere_problem,
        cmaes.Config(
            bound_handling="clip",
            function_tolerance=0.1,
            function_tolerance_window=10,
            restarts=1,
        ),
        50,
    ),
    "relaxation": (cut_problem, cmaes.Config(max_generations=40, relaxed_fraction=0.4), 40),
}


@pytest.mark.parametrize("name", list(CMAES_CASES))
def test_cmaes_ask_tell_equals_step(name: str) -> None:
    factory, cfg, generations = CMAES_CASES[name]
    problem, key = factory(), jax.random.PRNGKey(2)
    fused = run(cmaes, key, problem, cfg, max_steps=generations).state
    phases: list[int] = []
    state = _host_loop(
        cmaes, cmaes.init(key, problem, cfg), problem, cfg, generations, phases=phases
    )
    assert _leaves_equal(state, fused)
    if problem.relaxation is not None:  # both stages were driven, the relaxation first
        assert phases[0] == 0 and phases[-1] == 1 and phases == sorted(phases)
    if cfg.restarts:
        assert int(state.n_restarts) == 1
    r, rf = cmaes.result(state, problem, cfg), cmaes.result(fused, problem, cfg)
    assert r.fun == rf.fun and r.reason == rf.reason
    np.testing.assert_array_equal(r.x, rf.x)


def test_stopped_state_is_not_told() -> None:
    problem, cfg = sphere_problem(), ga.Config(max_generations=2)
    state = run(ga, jax.random.PRNGKey(0), problem, cfg, max_steps=5).state
    assert bool(ga.metrics(state)["stopped"])
    same, x = ga.ask(state, problem, cfg)
    assert same is state
    told = ga.tell(state, x, host_fun(problem)(np.asarray(x)), problem, cfg)
    assert _leaves_equal(told, state)


def test_tell_checks_shapes() -> None:
    problem = sphere_problem()
    state = cmaes.init(jax.random.PRNGKey(0), problem)
    state, x = cmaes.ask(state, problem)
    with pytest.raises(ValueError, match=r"tell needs candidates \(pop, 14\) and values \(pop,\)"):
        cmaes.tell(state, x, np.zeros(x.shape[0] + 1), problem)
    with pytest.raises(ValueError, match="tell needs candidates"):
        cmaes.tell(state, x[:, :3], np.zeros(x.shape[0]), problem)


def test_objective_follows_the_phase() -> None:
    problem = cut_problem()
    relaxed = cmaes.Config(relaxed_fraction=0.4)
    assert cmaes.objective(cmaes.init(jax.random.PRNGKey(0), problem, relaxed), problem) is (
        problem.relaxation
    )
    plain = cmaes.init(jax.random.PRNGKey(0), problem)  # relaxed_fraction = 0: no relaxation
    assert cmaes.objective(plain, problem) is problem
    state = ga.init(jax.random.PRNGKey(0), problem)  # the GA ignores a relaxation
    assert ga.objective(state, problem) is problem
