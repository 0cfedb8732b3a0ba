"""Shared analytic box problems (14 variables) for the optimizer tests.

Each problem is built once (cached) so that the jitted optimizer steps, which are static on the
problem's identity, compile once per problem.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax.optim import BoxProblem

D = 14
# The study's box (docs/trajectories.md, Eqs. 11-15) and its variable scaling B*1e4, C*1e2.
B_MIN = np.array([88, 89, 88.5, 89, 86.5, 89.3, 89]) * 1e-4
B_MAX = np.array([245, 261, 252, 248, 253, 260, 251]) * 1e-4
C_MIN = np.array([2.35, 2.19, 2.36, 2.27, 2.18, 2.35, 2.29])
C_MAX = np.array([4.09, 4.2, 4.10, 4.20, 4.20, 4.30, 4.11])
LOWER = np.concatenate([B_MIN, C_MIN])
UPPER = np.concatenate([B_MAX, C_MAX])
SCALE = np.array([1e4] * 7 + [1e2] * 7)
WIDTH = UPPER - LOWER


def shifted_sphere(center: np.ndarray) -> BoxProblem:
    """sum(((x - center) * scale / 100)^2) on the study's box: a sphere in scaled variables."""
    c = jnp.asarray(center)
    s = jnp.asarray(SCALE / 100.0)

    def fun(x: jax.Array) -> jax.Array:
        return jnp.sum(((x - c) * s) ** 2, axis=-1)

    return BoxProblem(LOWER, UPPER, fun, scale=SCALE, names=tuple(f"v{i}" for i in range(D)))


# Interior optimum at irregular fractions of the box.
FRACTIONS_IN = np.linspace(0.2, 0.8, D)
CENTER_IN = LOWER + FRACTIONS_IN * WIDTH
# Optimum outside the box in 6 coordinates (3 below, 3 above), inside in the others.
FRACTIONS_OUT = FRACTIONS_IN.copy()
FRACTIONS_OUT[[0, 4, 9]] = -0.3
FRACTIONS_OUT[[2, 7, 13]] = 1.25
CENTER_OUT = LOWER + FRACTIONS_OUT * WIDTH
ACTIVE_LOW = np.array([0, 4, 9])
ACTIVE_HIGH = np.array([2, 7, 13])
SOLUTION_OUT = np.clip(CENTER_OUT, LOWER, UPPER)


def rastrigin_fun(x: jax.Array) -> jax.Array:
    """Rastrigin, global minimum 0 at x = 0; local minima near the integer lattice."""
    return 10.0 * x.shape[-1] + jnp.sum(x**2 - 10.0 * jnp.cos(2 * jnp.pi * x), axis=-1)


@functools.cache
def sphere_in() -> BoxProblem:
    return shifted_sphere(CENTER_IN)


@functools.cache
def sphere_out() -> BoxProblem:
    return shifted_sphere(CENTER_OUT)


@functools.cache
def rastrigin() -> BoxProblem:
    return BoxProblem(np.full(D, -5.12), np.full(D, 5.12), rastrigin_fun)


@functools.cache
def nan_sphere() -> BoxProblem:
    """Sphere with its optimum at x0 = 2, but NaN wherever x0 > 0 (so the answer is x0 <= 0)."""
    c = jnp.full(D, 0.5).at[0].set(2.0)

    def fun(x: jax.Array) -> jax.Array:
        f = jnp.sum((x - c) ** 2, axis=-1)
        return jnp.where(x[:, 0] > 0, jnp.nan, f)

    return BoxProblem(np.full(D, -3.0), np.full(D, 3.0), fun)


# A linear constraint t_0 + t_1 >= CUT (t = box fractions) cutting off the interior optimum
# CENTER_IN, handled by the exact penalty 100 * (v + v**2) of v = max(0, (CUT - t_0 - t_1) / CUT)
# as the strict preset handles its constraints. The constrained optimum is the projection of
# FRACTIONS_IN onto the constraint (t_0 and t_1 move up by the same amount, inside the box).
CUT = 1.2
SHIFT = (CUT - FRACTIONS_IN[0] - FRACTIONS_IN[1]) / 2
SOLUTION_CUT = CENTER_IN + SHIFT * np.eye(D)[:2].sum(axis=0) * WIDTH


def _fractions(x: jax.Array) -> jax.Array:
    return (x - jnp.asarray(LOWER)) / jnp.asarray(WIDTH)


def cut_energy(x: jax.Array) -> jax.Array:
    """The unconstrained objective: sum((t - FRACTIONS_IN)^2) of the box fractions t."""
    return jnp.sum((_fractions(x) - jnp.asarray(FRACTIONS_IN)) ** 2, axis=-1)


def cut_penalized(x: jax.Array) -> jax.Array:
    """cut_energy plus the exact penalty of the constraint t_0 + t_1 >= CUT."""
    t = _fractions(x)
    v = jnp.maximum(0.0, (CUT - t[:, 0] - t[:, 1]) / CUT)
    return cut_energy(x) + 100.0 * (v + v * v)


@functools.cache
def cut_sphere() -> BoxProblem:
    """The penalized problem alone (no relaxation)."""
    return BoxProblem(LOWER, UPPER, cut_penalized, scale=SCALE)


@functools.cache
def cut_sphere_relaxed() -> BoxProblem:
    """The penalized problem with the unconstrained sphere as its relaxation."""
    relaxation = BoxProblem(LOWER, UPPER, cut_energy, scale=SCALE)
    return BoxProblem(LOWER, UPPER, cut_penalized, scale=SCALE, relaxation=relaxation)


def _cut_staged_fun(x: jax.Array, relaxed: jax.Array) -> jax.Array:
    """Both stages of ``cut_sphere_relaxed`` in one function: the penalty unless ``relaxed``."""
    t = _fractions(x)
    v = jnp.maximum(0.0, (CUT - t[:, 0] - t[:, 1]) / CUT)
    return cut_energy(x) + jnp.where(relaxed, 0.0, 100.0 * (v + v * v))


def _cut_staged_value_and_grad(x: jax.Array, relaxed: jax.Array):
    f, pullback = jax.vjp(lambda y: _cut_staged_fun(y, relaxed), x)
    return f, pullback(jnp.ones_like(f))[0]


@functools.cache
def cut_sphere_staged() -> BoxProblem:
    """``cut_sphere_relaxed`` with its two stages also given as one traced function."""
    problem = cut_sphere_relaxed()
    return dataclasses.replace(problem, staged=(_cut_staged_fun, _cut_staged_value_and_grad))
