"""Multistart projected BFGS: screening, bounds, line searches, finite differences, lanes,
distinct minima, the relaxation stage."""

from __future__ import annotations

import functools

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
    rastrigin_fun,
    sphere_in,
    sphere_out,
)

from baxter_jax.optim import BoxProblem, multistart, run

D = 14
EXACT = multistart.Config()
FORWARD = multistart.Config(gradient="forward")
WOLFE = multistart.Config(line_search="wolfe")
WOLFE_FORWARD = multistart.Config(line_search="wolfe", gradient="forward")
CONFIGS = [EXACT, FORWARD, WOLFE, WOLFE_FORWARD]
IDS = ["exact", "forward", "wolfe-exact", "wolfe-forward"]


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_sphere_inside(cfg: multistart.Config) -> None:
    problem = sphere_in()
    out = run(multistart, jax.random.PRNGKey(0), problem, cfg, max_steps=20)
    r = out.result
    assert out.stop == "optimizer" and r.stopped
    assert np.max(np.abs(r.x - CENTER_IN) / WIDTH) < 1e-7
    assert len(r.minima) == 1 and len(r.minima[0].lanes) == cfg.n_starts
    assert r.n_fev == r.n_fev_trial + r.lane_fev.sum()
    assert r.n_fev_trial == 1024
    fd = D if cfg.gradient == "forward" else 0
    trials = r.lane_fev - fd * r.lane_gev  # a finite-difference gradient costs d evaluations
    assert np.all(trials >= r.lane_iterations)
    assert np.all(trials <= cfg.max_line_search * r.lane_iterations)
    if cfg.line_search == "wolfe":  # gradients at the trials that pass Armijo (+1: the start)
        assert np.all(r.lane_gev >= r.lane_iterations + 1) and np.all(r.lane_gev <= trials + 1)
    else:
        assert np.all(r.lane_gev <= r.lane_iterations + 1)


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_sphere_outside_bounds_active(cfg: multistart.Config) -> None:
    problem = sphere_out()
    r = run(multistart, jax.random.PRNGKey(1), problem, cfg, max_steps=20).result
    assert r.stopped
    z_best = problem.to_scaled(jnp.asarray(r.x))
    lo, hi = problem.scaled_bounds()
    # The projection puts bound-active coordinates exactly on the bound.
    np.testing.assert_array_equal(z_best[ACTIVE_LOW], lo[ACTIVE_LOW])
    np.testing.assert_array_equal(z_best[ACTIVE_HIGH], hi[ACTIVE_HIGH])
    assert np.max(np.abs(r.x - SOLUTION_OUT) / WIDTH) < 1e-7
    assert all(reason == multistart.LANE_REASONS[multistart.GTOL] for reason in r.lane_reason)


def test_fd_step_is_fmincons() -> None:
    scale = np.array([10.0] * 7 + [0.1] * 7)
    rng = np.random.default_rng(0)
    m = rng.normal(size=(D, D))
    a = m @ m.T + D * np.eye(D)
    b = rng.normal(size=D)

    def fun(x: jax.Array) -> jax.Array:
        return 0.5 * jnp.einsum("ni,ij,nj->n", x, jnp.asarray(a), x) + x @ jnp.asarray(b)

    problem = BoxProblem(-2.0 * np.ones(D), 2.0 * np.ones(D), fun, scale=scale)
    lo, hi = (np.asarray(v) for v in problem.scaled_bounds())
    z = np.array(
        [0.0, -3.0, 5.0, 0.5, -0.5, 19.9999999999, -20.0, 0.0, -0.15, 0.1, 0.01, -0.01, 0.2, -0.2]
    )
    h = np.sqrt(np.finfo(np.float64).eps)
    assert h == pytest.approx(1.4901161193847656e-08)
    expected = h * np.where(z >= 0, 1.0, -1.0) * np.maximum(np.abs(z), 1.0)
    leaves = (z + expected > hi) | (z + expected < lo)
    assert leaves.tolist() == [False] * 5 + [True, True] + [False] * 5 + [True, True]
    expected = np.where(leaves, -expected, expected)  # backward where forward leaves the box
    delta = np.asarray(multistart.fd_steps(jnp.asarray(z), h, lo, hi))
    np.testing.assert_array_equal(delta, expected)

    def f_np(zz: np.ndarray) -> float:
        x = zz / scale
        return 0.5 * x @ a @ x + b @ x

    fz = problem.eval_scaled(jnp.asarray(z)[None])
    g = np.asarray(multistart.fd_gradient(problem, jnp.asarray(z)[None], fz))[0]
    by_hand = np.array([(f_np(z + delta[i] * np.eye(D)[i]) - f_np(z)) / delta[i] for i in range(D)])
    # the two routes round f differently (XLA's einsum vs numpy's BLAS): a difference of f's
    # rounding error, a few eps * |f|, divided by the step is allowed, no more
    rounding = 8 * np.finfo(np.float64).eps * (abs(f_np(z)) + 1.0) / np.abs(delta)
    assert np.all(np.abs(g - by_hand) <= rounding + 1e-6 * np.abs(by_hand)), (g - by_hand, rounding)
    # On a quadratic, forward differences are exact up to 0.5 * H_ii * delta_i.
    hess_z = a / np.outer(scale, scale)
    exact = (a @ (z / scale) + b) / scale
    np.testing.assert_allclose(g, exact + 0.5 * np.diag(hess_z) * delta, rtol=1e-6, atol=1e-6)
    # A user-set h is used as given.
    delta4 = np.asarray(multistart.fd_steps(jnp.asarray(z), 1e-4, lo, hi))
    np.testing.assert_allclose(np.abs(delta4), 1e-4 * np.maximum(np.abs(z), 1.0), rtol=1e-15)


def _tilted_himmelblau(x: jax.Array) -> jax.Array:
    """Himmelblau (4 minima) in x0, x1, tilted so the minima differ; a sphere in the rest."""
    u, v = x[:, 0], x[:, 1]
    him = (u**2 + v - 11) ** 2 + (u + v**2 - 7) ** 2 + 0.5 * u
    return him + jnp.sum((x[:, 2:] - 0.5) ** 2, axis=-1)


@functools.cache
def himmelblau() -> BoxProblem:
    return BoxProblem(np.full(D, -5.0), np.full(D, 5.0), _tilted_himmelblau)


@pytest.mark.parametrize("cfg", [EXACT, WOLFE], ids=["armijo", "wolfe"])
def test_distinct_minima_sorted_and_stationary(cfg: multistart.Config) -> None:
    problem = himmelblau()
    r = run(multistart, jax.random.PRNGKey(2), problem, cfg, max_steps=30).result
    assert r.stopped
    values = [m.fun for m in r.minima]
    assert len(r.minima) == 4
    assert values == sorted(values) and values[0] == r.fun
    lanes = sorted(lane for m in r.minima for lane in m.lanes)
    assert lanes == list(range(cfg.n_starts))
    grad = jax.vmap(jax.grad(lambda x: _tilted_himmelblau(x[None])[0]))
    for m in r.minima:
        assert m.converged
        # Lanes may stop on the 1e-6 relative function or step change (fmincon-like).
        assert float(jnp.max(jnp.abs(grad(jnp.asarray(m.x)[None])))) < 1e-3
    xs = np.array([m.x[:2] for m in r.minima])
    assert np.min(np.linalg.norm(xs[:, None] - xs[None], axis=-1) + 10 * np.eye(4)) > 1.0


def test_rastrigin_local_minima() -> None:
    """Gradient multistart ends in local minima of Rastrigin (the global one is 1 in 10^14 of the box)."""
    problem = rastrigin()
    # stop on the projected gradient or the step instead
    cfg = multistart.Config(function_tolerance=1e-12)
    r = run(multistart, jax.random.PRNGKey(0), problem, cfg, max_steps=30).result
    assert r.stopped and r.fun < np.min(r.f_start)
    grad = jax.grad(lambda x: rastrigin_fun(x[None])[0])
    for m in r.minima:
        assert float(jnp.max(jnp.abs(grad(jnp.asarray(m.x))))) < 1e-3
        np.testing.assert_allclose(m.x, np.round(m.x), atol=0.03)
    assert len({tuple(np.round(m.x)) for m in r.minima}) == len(r.minima)


def test_lanes_fixed_iterations_and_frozen() -> None:
    problem = himmelblau()
    cfg = multistart.Config(iterations_per_step=1, gradient="forward")
    state = multistart.init(jax.random.PRNGKey(3), problem, cfg)
    for _ in range(60):
        new = multistart.step(state, problem, cfg)
        assert int(jnp.max(new.iterations)) <= int(new.steps) * cfg.iterations_per_step
        done = np.asarray(state.lane_stop) != 0
        np.testing.assert_array_equal(np.asarray(new.x)[done], np.asarray(state.x)[done])
        np.testing.assert_array_equal(
            np.asarray(new.lane_fev)[done], np.asarray(state.lane_fev)[done]
        )
        state = new
    assert bool(state.stop_code)
    assert len(set(np.asarray(state.iterations).tolist())) > 1  # lanes finished at different times
    again = multistart.step(state, problem, cfg)
    for a, b in zip(jax.tree_util.tree_leaves(again), jax.tree_util.tree_leaves(state)):
        np.testing.assert_array_equal(a, b)


def test_x0_is_lane_zero_and_bad_configs() -> None:
    problem = sphere_in()
    x0 = tuple(LOWER + 0.01 * WIDTH)
    state = multistart.init(jax.random.PRNGKey(0), problem, multistart.Config(x0=x0))
    np.testing.assert_allclose(problem.to_original(state.x_start[0]), x0, rtol=1e-14)
    with pytest.raises(ValueError, match="x0 must be 14 values inside"):
        multistart.init(jax.random.PRNGKey(0), problem, multistart.Config(x0=tuple(UPPER * 2)))
    with pytest.raises(ValueError, match=r"gradient must be one of \['exact', 'forward'\]"):
        multistart.Config(gradient="central")
    with pytest.raises(ValueError, match="must be >= n_starts"):
        multistart.Config(n_starts=64, n_sobol=16, n_uniform=16)
    with pytest.raises(ValueError, match=r"fd_step must be a number in \(0.0, 1.0\]"):
        multistart.Config(fd_step=0.0)
    with pytest.raises(ValueError, match="unknown"):
        multistart.Config.from_dict({"tol": 1e-3})
    with pytest.raises(ValueError, match=r"line_search must be one of \['armijo', 'wolfe'\]"):
        multistart.Config(line_search="exact")
    with pytest.raises(ValueError, match=r"wolfe must be a number in \(0.0001, 1.0\), got 0.0001"):
        multistart.Config(wolfe=1e-4)
    with pytest.raises(ValueError, match=r"relaxed_fraction must be a number in \[0.0, 1.0\)"):
        multistart.Config(relaxed_fraction=1.0)


F_CUT = float(cut_energy(jnp.asarray(SOLUTION_CUT)[None])[0])


@pytest.mark.parametrize("cfg", [EXACT, WOLFE], ids=["armijo", "wolfe"])
def test_linear_constraint_by_exact_penalty(cfg: multistart.Config) -> None:
    """Both line searches reach the kink of the exact penalty where the constrained minimum is."""
    r = run(multistart, jax.random.PRNGKey(0), cut_sphere(), cfg, max_steps=40).result
    assert r.stopped and r.fun == pytest.approx(F_CUT, rel=2e-5)
    assert np.max(np.abs(r.x - SOLUTION_CUT) / WIDTH) < 3e-3


def test_relaxation_first() -> None:
    problem = cut_sphere_relaxed()
    cfg = multistart.Config(line_search="wolfe", relaxed_fraction=0.5, iterations_per_step=2)
    state = multistart.init(jax.random.PRNGKey(0), problem, cfg)
    # the trial points are screened on the relaxation (the sphere without the penalty)
    np.testing.assert_allclose(
        state.f_start, cut_energy(problem.to_original(state.x_start)), rtol=1e-12
    )
    assert int(state.phase) == 0 and multistart.metrics(state)["best_f"] == np.inf
    assert multistart.result(state, problem, cfg).reason == "running (on the relaxation)"
    relaxed_steps = 0
    while int(state.phase) == 0:
        state = multistart.step(state, problem, cfg)
        relaxed_steps += 1
    assert relaxed_steps * cfg.iterations_per_step <= 0.5 * cfg.max_iterations
    # every lane restarted on the problem from its end point on the relaxation, H fresh
    assert bool(jnp.all(state.fresh)) and bool(jnp.all(state.lane_stop == multistart.RUNNING))
    np.testing.assert_allclose(state.f, problem.fun(problem.to_original(state.x)), rtol=1e-12)
    out = run(multistart, jax.random.PRNGKey(0), problem, cfg, max_steps=100)
    r = out.result
    assert r.stopped and r.fun == pytest.approx(F_CUT, rel=2e-5)
    assert np.max(np.abs(r.x - SOLUTION_CUT) / WIDTH) < 3e-3
    assert int(out.state.clock) <= cfg.max_iterations
    assert r.n_fev == r.n_fev_trial + r.lane_fev.sum() and np.all(r.lane_gev >= 2)


def _narrow_wall_well(x: jax.Array) -> jax.Array:
    """A deep broad well at the corner (0, 0) of (x0, x1), a shallow minimum at (1, 1)."""
    u, v = x[:, 0], x[:, 1]
    return (
        0.25 * (2 - u - v)
        - jnp.exp(-(u**2 + v**2) / 0.16)
        + jnp.sum(10 * (x[:, 2:] - 0.5) ** 2, axis=-1)
    )


def _walled(x: jax.Array) -> jax.Array:
    """The well cut off by x0 + x1 >= 0.4 (exact penalty): a narrow basin along the wall."""
    v = jnp.maximum(0.0, (0.4 - x[:, 0] - x[:, 1]) / 0.4)
    return _narrow_wall_well(x) + 100.0 * (v + v * v)


@functools.cache
def walled_well() -> tuple[BoxProblem, BoxProblem]:
    relaxation = BoxProblem(np.zeros(D), np.ones(D), _narrow_wall_well)
    return (
        BoxProblem(np.zeros(D), np.ones(D), _walled),
        BoxProblem(np.zeros(D), np.ones(D), _walled, relaxation=relaxation),
    )


def test_relaxation_finds_the_narrow_basin_beside_the_wall() -> None:
    """The screening on the penalized problem misses the wall's basin; on the relaxation not."""
    plain, relaxed = walled_well()
    wall_optimum = float(_narrow_wall_well(jnp.full((1, D), 0.5).at[0, :2].set(0.2))[0])
    cfg = multistart.Config(
        n_starts=4, n_sobol=16, n_uniform=16, line_search="wolfe", relaxed_fraction=0.5
    )
    found = {}
    for name, problem in (("plain", plain), ("relaxed", relaxed)):
        values = [
            run(multistart, jax.random.PRNGKey(seed), problem, cfg, max_steps=40).result.fun
            for seed in range(6)
        ]
        found[name] = [v == pytest.approx(wall_optimum, abs=1e-4) for v in values]
    assert all(found["relaxed"]) and not all(found["plain"]), found
