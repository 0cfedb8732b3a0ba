"""Test functions with known sensitivity indices, for checking the estimators.

The functions accept NumPy arrays (and return float64 NumPy) or JAX arrays / tracers (and return
JAX arrays), so they serve both the Sobol' code (batched calls) and the gradient code (``grad``).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "ISHIGAMI_LOWER",
    "ISHIGAMI_UPPER",
    "ishigami",
    "ishigami_dgsm",
    "ishigami_indices",
    "ishigami_variance",
    "linear_indices",
    "linear_model",
]

ISHIGAMI_LOWER = np.full(3, -math.pi)
ISHIGAMI_UPPER = np.full(3, math.pi)


def _xp(x: Any):
    """The array namespace matching ``x``: jax.numpy for JAX arrays and tracers, else NumPy."""
    return jnp if isinstance(x, jax.Array) else np


def ishigami(x: Any, a: float = 7.0, b: float = 0.1) -> Any:
    """Ishigami function f = sin x1 + a sin^2 x2 + b x3^4 sin x1.

    Args:
        x: shape (..., 3); the standard box is [-pi, pi]^3.
    Returns:
        shape (...).
    """
    xp = _xp(x)
    x = x if xp is jnp else np.asarray(x, dtype=np.float64)
    if x.shape[-1] != 3:
        raise ValueError(f"ishigami takes inputs of shape (..., 3); got {x.shape}")
    x1, x2, x3 = x[..., 0], x[..., 1], x[..., 2]
    return xp.sin(x1) + a * xp.sin(x2) ** 2 + b * x3**4 * xp.sin(x1)


def ishigami_variance(a: float = 7.0, b: float = 0.1) -> float:
    """Variance of the Ishigami function for uniform inputs on [-pi, pi]^3."""
    pi = math.pi
    return a**2 / 8 + b * pi**4 / 5 + b**2 * pi**8 / 18 + 0.5


def ishigami_indices(a: float = 7.0, b: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Analytic first-order and total Sobol' indices of the Ishigami function, each shape (3,).

    For a = 7, b = 0.1: S = (0.3139, 0.4424, 0), S_T = (0.5576, 0.4424, 0.2437).
    """
    pi = math.pi
    var = ishigami_variance(a, b)
    v1 = 0.5 * (1 + b * pi**4 / 5) ** 2
    v2 = a**2 / 8
    v13 = 8 * b**2 * pi**8 / 225
    first = np.array([v1, v2, 0.0]) / var
    total = np.array([v1 + v13, v2, v13]) / var
    return first, total


def ishigami_dgsm(a: float = 7.0, b: float = 0.1) -> np.ndarray:
    """Analytic DGSM nu_i = E[(df/dx_i)^2] of the Ishigami function on [-pi, pi]^3, shape (3,)."""
    pi = math.pi
    nu1 = 0.5 * (1 + 2 * b * pi**4 / 5 + b**2 * pi**8 / 9)
    nu2 = a**2 / 2
    nu3 = 16 * b**2 * (pi**6 / 7) * 0.5
    return np.array([nu1, nu2, nu3])


def linear_model(x: Any, coeffs: Any) -> Any:
    """Additive linear model f = sum_i c_i x_i.

    Args:
        x: shape (..., d).
        coeffs: shape (d,).
    Returns:
        shape (...).
    """
    xp = _xp(x)
    x = x if xp is jnp else np.asarray(x, dtype=np.float64)
    c = xp.asarray(coeffs)
    if x.shape[-1] != c.shape[-1]:
        raise ValueError(f"linear_model: x has {x.shape[-1]} variables, coeffs has {c.shape}")
    return x @ c


def linear_indices(coeffs: Any, lower: Any, upper: Any) -> np.ndarray:
    """Analytic Sobol' indices of :func:`linear_model` for uniform inputs, shape (d,).

    The model is additive, so first-order and total indices coincide:
    S_i = S_Ti = c_i^2 (b_i - a_i)^2 / sum_j c_j^2 (b_j - a_j)^2.
    """
    c = np.asarray(coeffs, dtype=np.float64)
    w = np.asarray(upper, dtype=np.float64) - np.asarray(lower, dtype=np.float64)
    v = c**2 * w**2 / 12.0
    return v / v.sum()
