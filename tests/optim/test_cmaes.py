"""CMA-ES: defaults, box transformation, accuracy on analytic problems, the relaxation stage."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from optim_problems import (
    ACTIVE_HIGH,
    ACTIVE_LOW,
    CENTER_IN,
    LOWER,
    SOLUTION_CUT,
    SOLUTION_OUT,
    UPPER,
    WIDTH,
    cut_energy,
    cut_sphere,
    cut_sphere_relaxed,
    rastrigin,
    sphere_in,
    sphere_out,
)

from baxter_jax.optim import cmaes, run


def test_tutorial_defaults() -> None:
    c = cmaes.constants(14, cmaes.Config())
    assert (c.lam, c.mu) == (4 + math.floor(3 * math.log(14)), 5)
    np.testing.assert_allclose(c.weights.sum(), 1.0)
    assert np.all(np.diff(c.weights) < 0)
    np.testing.assert_allclose(c.mu_eff, 1 / np.sum(c.weights**2))
    np.testing.assert_allclose(c.c_sigma, (c.mu_eff + 2) / (14 + c.mu_eff + 5))
    np.testing.assert_allclose(c.c_1, 2 / (15.3**2 + c.mu_eff))


def test_box_transform() -> None:
    lo, hi = jnp.asarray(LOWER * 100), jnp.asarray(UPPER * 100)
    x = jnp.linspace(-3, 3, 601)[:, None] * (hi - lo) + lo
    y = cmaes.box_transform(x, lo, hi)
    assert bool(jnp.all((y >= lo) & (y <= hi)))
    interior = lo + jnp.linspace(0, 1, 101)[:, None] * (hi - lo)
    back = cmaes.box_transform(cmaes.box_transform_inverse(interior, lo, hi), lo, hi)
    np.testing.assert_allclose(back, interior, rtol=1e-12, atol=1e-9)
    mid = 0.5 * (lo + hi)
    np.testing.assert_array_equal(cmaes.box_transform(mid, lo, hi), mid)  # identity inside


def test_sphere_inside() -> None:
    problem = sphere_in()
    out = run(cmaes, jax.random.PRNGKey(0), problem, max_steps=1000)
    assert out.stop == "optimizer"
    assert out.result.reason.startswith(("tolfun", "tolx"))
    np.testing.assert_allclose(out.result.x, CENTER_IN, atol=1e-6 * WIDTH.max(), rtol=0)
    assert np.max(np.abs(out.result.x - CENTER_IN) / WIDTH) < 1e-6
    assert out.result.n_fev == 11 * out.result.n_steps


def test_sphere_outside_bounds_active() -> None:
    problem = sphere_out()
    r = run(cmaes, jax.random.PRNGKey(1), problem, max_steps=1000).result
    assert r.stopped
    assert np.all((r.x >= LOWER) & (r.x <= UPPER))
    rel = np.abs(r.x - SOLUTION_OUT) / WIDTH
    assert np.max(rel[ACTIVE_LOW]) < 1e-8
    assert np.max(rel[ACTIVE_HIGH]) < 1e-8
    assert np.max(rel) < 1e-6


def test_rastrigin_global_minimum() -> None:
    """A large population (400) solves 14-D Rastrigin most of the time; 3 seeds are run."""
    problem = rastrigin()
    cfg = cmaes.Config(population_size=400)
    values = [
        run(cmaes, jax.random.PRNGKey(seed), problem, cfg, max_steps=600).result.fun
        for seed in range(3)
    ]
    assert min(values) < 1e-8
    assert max(values) < 2.0  # others end at most a couple of unit basins away


def test_x0_and_bad_configs() -> None:
    problem = sphere_in()
    state = cmaes.init(jax.random.PRNGKey(0), problem, cmaes.Config(x0=tuple(CENTER_IN)))
    np.testing.assert_allclose(
        problem.to_original(cmaes.box_transform(state.mean, *problem.scaled_bounds())),
        CENTER_IN,
        rtol=1e-12,
    )
    with pytest.raises(ValueError, match="x0 must be 14 values inside"):
        cmaes.init(jax.random.PRNGKey(0), problem, cmaes.Config(x0=tuple(UPPER + 1)))
    with pytest.raises(
        ValueError, match=r"population_size must be an integer in \[2, inf\), got 1"
    ):
        cmaes.Config(population_size=1)
    with pytest.raises(ValueError, match=r"sigma0 must be a number in \(0.0, inf\), got 0.0"):
        cmaes.Config(sigma0=0.0)
    with pytest.raises(ValueError, match=r"mu must be an integer in \[1, 10\], got 11"):
        cmaes.Config(population_size=10, mu=11)
    with pytest.raises(ValueError, match="unknown"):
        cmaes.Config.from_dict({"lambda": 10})
    with pytest.raises(ValueError, match=r"relaxed_fraction must be a number in \[0.0, 1.0\)"):
        cmaes.Config(relaxed_fraction=1.0)
    with pytest.raises(ValueError, match=r"restart_sigma0 must be a number in \(0.0, inf\)"):
        cmaes.Config(restart_sigma0=0.0)


F_CUT = float(cut_energy(jnp.asarray(SOLUTION_CUT)[None])[0])


@pytest.mark.parametrize("relaxed", [False, True], ids=["penalty", "relaxation-first"])
def test_linear_constraint_by_exact_penalty(relaxed: bool) -> None:
    """The penalized minimum is the constrained one (the projection onto the constraint)."""
    problem = cut_sphere_relaxed() if relaxed else cut_sphere()
    cfg = cmaes.Config(max_generations=1000, relaxed_fraction=0.4)
    out = run(cmaes, jax.random.PRNGKey(3), problem, cfg, max_steps=1000)
    r = out.result
    assert r.fun == pytest.approx(F_CUT, rel=1e-5)
    assert np.max(np.abs(r.x - SOLUTION_CUT) / WIDTH) < 3e-3
    best = out.history["best_f"]
    relaxed_steps = int(np.sum(~np.isfinite(best)))  # best_f is of the problem: inf before it
    assert (relaxed_steps > 0) == relaxed and relaxed_steps <= 0.4 * cfg.max_generations
    assert np.all(np.diff(best[relaxed_steps:]) <= 0)
    assert r.n_fev == 11 * r.n_steps and int(out.state.phase) == 1


def test_relaxation_stage_and_restart() -> None:
    problem = cut_sphere_relaxed()
    cfg = cmaes.Config(max_generations=100, relaxed_fraction=0.3, restart_sigma0=0.05)
    state = cmaes.init(jax.random.PRNGKey(0), problem, cfg)
    assert int(state.phase) == 0
    for generation in range(1, 31):
        state = cmaes.step(state, problem, cfg)
        if int(state.phase) == 1:
            break
    # the relaxation's own stopping criteria do not fire this early: its share ends it
    assert generation == 30 and int(state.phase_generation) == 0
    assert float(state.best_f) == np.inf and np.isfinite(float(state.relaxed_f))
    r = cmaes.result(state, problem, cfg)
    assert r.fun == np.inf and r.reason == "running"
    lower, upper = problem.scaled_bounds()
    np.testing.assert_allclose(  # the restart is centred on the relaxation's best point
        cmaes.box_transform(state.mean, lower, upper), state.relaxed_x, rtol=1e-12
    )
    np.testing.assert_allclose(float(state.sigma), 0.05 * float(jnp.mean(upper - lower)))
    state = cmaes.step(state, problem, cfg)
    assert np.isfinite(float(state.best_f)) and int(state.phase_generation) == 1
    # relaxed_fraction = 0 ignores the relaxation: the run is the penalized problem's own
    plain = cmaes.Config(max_generations=100, relaxed_fraction=0.0)
    a = run(cmaes, jax.random.PRNGKey(1), cut_sphere_relaxed(), plain, max_steps=5).state
    b = run(cmaes, jax.random.PRNGKey(1), cut_sphere(), plain, max_steps=5).state
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_clip_bounds_with_distance_penalty() -> None:
    """bound_handling='clip': every evaluated point is the projection onto the box; the optimum with
    active bounds (sphere centred outside) and the interior one are found."""
    cfg = cmaes.Config(bound_handling="clip")
    r = run(cmaes, jax.random.PRNGKey(1), sphere_out(), cfg, max_steps=1500).result
    assert np.all((r.x >= LOWER) & (r.x <= UPPER))
    rel = np.abs(r.x - SOLUTION_OUT) / WIDTH
    assert np.max(rel[ACTIVE_LOW]) == 0.0 and np.max(rel[ACTIVE_HIGH]) == 0.0  # on the bound
    assert np.max(rel) < 1e-6
    r = run(cmaes, jax.random.PRNGKey(0), sphere_in(), cfg, max_steps=1500).result
    assert np.max(np.abs(r.x - CENTER_IN) / WIDTH) < 1e-6
    with pytest.raises(
        ValueError, match=r"bound_handling must be one of \['transform', 'clip'\], got 'mirror'"
    ):
        cmaes.Config(bound_handling="mirror")
    with pytest.raises(ValueError, match=r"clip_penalty must be a number in \[0.0, inf\)"):
        cmaes.Config(clip_penalty=-1.0)


def test_restarts_after_convergence_keep_the_best() -> None:
    """restarts=2: a run that converges restarts from a uniform random mean twice, then stops;
    the best point is never lost; restarts=0 stops at the first convergence."""
    problem = sphere_in()
    once = run(
        cmaes, jax.random.PRNGKey(0), problem, cmaes.Config(function_tolerance=1e-8), max_steps=3000
    )
    cfg = cmaes.Config(function_tolerance=1e-8, restarts=2, max_generations=3000)
    bound = cmaes.make(problem, cfg)
    state = bound.init(jax.random.PRNGKey(0))
    best, means = np.inf, []
    while not bool(state.stop_code):
        restarts = int(state.n_restarts)
        state = bound.step(state)
        assert float(state.best_f) <= best  # monotone best
        best = float(state.best_f)
        if int(state.n_restarts) > restarts:
            means.append(np.asarray(state.mean))
    assert int(state.n_restarts) == 2 and len(means) == 2
    assert not np.allclose(means[0], means[1])  # fresh random means
    r = bound.result(state)
    assert r.reason.endswith("after 2 restarts") and r.reason.startswith(("tolfun", "tolx"))
    assert r.n_steps > once.result.n_steps and r.fun <= once.result.fun * (1 + 1e-6) + 1e-12
    assert np.max(np.abs(r.x - CENTER_IN) / WIDTH) < 1e-6
