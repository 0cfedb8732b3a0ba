"""Gradient-based global sensitivity (derivative-based global sensitivity measures, DGSM).

N points are drawn uniformly in a box (scrambled Sobol' or plain pseudo-random, as the study
did), f and its gradient are evaluated there in bounded-memory chunks, and per variable we report
the distribution of df/dx_i (mean, mean |.|, std, quantiles), on the raw variables and optionally
on scaled ones, plus the DGSM

    nu_i = E[(df/dx_i)^2]

and its upper bound on the total Sobol' index for uniform inputs on [a_i, b_i]
(Sobol' & Kucherenko 2009, Poincare inequality):

    S_Ti <= nu_i (b_i - a_i)^2 / (pi^2 Var f).

The bound is invariant under rescaling of the variables.

Reference: I. M. Sobol', S. Kucherenko, Math. Comput. Simul. 79 (2009) 3009-3017.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import jax
import numpy as np

from baxter_jax.sensitivity._common import (
    SeedLike,
    as_box,
    as_names,
    check_chunk_size,
    check_finite,
    check_n,
    padded_chunks,
    scale_to_box,
    seed_to_int,
    sobol_unit,
)

__all__ = [
    "DEFAULT_QUANTILES",
    "GradientResult",
    "GradientStats",
    "batched_value_and_grad",
    "gradient_sensitivity",
]

DEFAULT_QUANTILES: tuple[float, ...] = (0.05, 0.25, 0.5, 0.75, 0.95)

ValueAndGrad = Callable[[Any], tuple[Any, Any]]


@dataclass(frozen=True, eq=False)
class GradientStats:
    """Per-variable statistics of sampled partial derivatives df/dx_i.

    Attributes:
        mean: E[df/dx_i], shape (d,), units of f per unit of x_i.
        mean_abs: E[|df/dx_i|], shape (d,).
        std: sample standard deviation (ddof = 1), shape (d,).
        quantile_levels: the probabilities, shape (k,), e.g. (0.05, 0.25, 0.5, 0.75, 0.95).
        quantiles: shape (k, d); row j is the ``quantile_levels[j]`` quantile.
    """

    mean: np.ndarray
    mean_abs: np.ndarray
    std: np.ndarray
    quantile_levels: np.ndarray
    quantiles: np.ndarray

    @classmethod
    def from_samples(cls, grads: np.ndarray, levels: Sequence[float]) -> GradientStats:
        """Statistics of gradient samples of shape (n, d)."""
        lv = np.asarray(levels, dtype=np.float64)
        return cls(
            mean=grads.mean(axis=0),
            mean_abs=np.abs(grads).mean(axis=0),
            std=grads.std(axis=0, ddof=1),
            quantile_levels=lv,
            quantiles=np.quantile(grads, lv, axis=0),
        )

    def quantile(self, level: float) -> np.ndarray:
        """The stored quantile at ``level`` (one of ``quantile_levels``), shape (d,)."""
        hits = np.flatnonzero(np.isclose(self.quantile_levels, level))
        if hits.size == 0:
            raise ValueError(
                f"quantile level {level} was not computed; available: "
                f"{self.quantile_levels.tolist()}"
            )
        return self.quantiles[hits[0]]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "mean": self.mean.tolist(),
            "mean_abs": self.mean_abs.tolist(),
            "std": self.std.tolist(),
            "quantile_levels": self.quantile_levels.tolist(),
            "quantiles": self.quantiles.tolist(),
        }


@dataclass(frozen=True, eq=False)
class GradientResult:
    """Gradient-based global sensitivity of f over a box.

    Attributes:
        names: variable names, length d.
        lower, upper: the box, shape (d,).
        n_samples: number of sample points N.
        method: ``'sobol'`` or ``'uniform'``.
        raw: :class:`GradientStats` of df/dx_i.
        scale: shape (d,) or None; the scaled variable is u_i = x_i * scale_i.
        scaled: :class:`GradientStats` of df/du_i = (df/dx_i) / scale_i, or None.
        dgsm: nu_i = E[(df/dx_i)^2] on the raw variables, shape (d,).
        dgsm_stderr: Monte Carlo standard error of ``dgsm``, shape (d,).
        total_index_bound: nu_i (b_i - a_i)^2 / (pi^2 Var f), an upper bound on S_Ti, shape (d,).
        output_mean, output_variance: sample mean and variance (ddof = 1) of f.
        points, values, gradients: the samples, shapes (N, d), (N,), (N, d), kept only when
            requested (``keep_samples=True``), else None.
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    n_samples: int
    method: str
    raw: GradientStats
    scale: np.ndarray | None
    scaled: GradientStats | None
    dgsm: np.ndarray
    dgsm_stderr: np.ndarray
    total_index_bound: np.ndarray
    output_mean: float
    output_variance: float
    points: np.ndarray | None = None
    values: np.ndarray | None = None
    gradients: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the raw samples are left out)."""
        return {
            "method": "dgsm",
            "sampling": self.method,
            "names": list(self.names),
            "lower": self.lower.tolist(),
            "upper": self.upper.tolist(),
            "n_samples": int(self.n_samples),
            "raw": self.raw.to_dict(),
            "scale": None if self.scale is None else self.scale.tolist(),
            "scaled": None if self.scaled is None else self.scaled.to_dict(),
            "dgsm": self.dgsm.tolist(),
            "dgsm_stderr": self.dgsm_stderr.tolist(),
            "total_index_bound": self.total_index_bound.tolist(),
            "output_mean": float(self.output_mean),
            "output_variance": float(self.output_variance),
        }


def batched_value_and_grad(fun: Callable[[Any], Any]) -> ValueAndGrad:
    """Turn a scalar JAX function of one point, ``(d,) -> ()``, into a jitted batched
    ``(m, d) -> ((m,), (m, d))`` value-and-gradient function (``jit(vmap(value_and_grad))``)."""
    return jax.jit(jax.vmap(jax.value_and_grad(fun)))


def _evaluate(
    value_and_grad: ValueAndGrad, x: np.ndarray, chunk_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Values (n,) and gradients (n, d) at ``x`` (n, d), one chunk at a time.

    Each chunk's results are copied to host memory before the next chunk is launched, so memory
    is bounded by one chunk.
    """
    n, d = x.shape
    values = np.empty(n, dtype=np.float64)
    grads = np.empty((n, d), dtype=np.float64)
    start = 0
    for chunk, n_valid in padded_chunks(x, chunk_size):
        m = chunk.shape[0]
        out = value_and_grad(chunk)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise ValueError(
                "value_and_grad must return a pair (values (m,), gradients (m, d)); "
                f"got {type(out).__name__}"
            )
        v = np.asarray(out[0], dtype=np.float64)
        g = np.asarray(out[1], dtype=np.float64)
        if v.shape != (m,) or g.shape != (m, d):
            raise ValueError(
                f"value_and_grad must map a batch of shape {chunk.shape} to values of shape "
                f"({m},) and gradients of shape ({m}, {d}); got {v.shape} and {g.shape}"
            )
        values[start : start + n_valid] = v[:n_valid]
        grads[start : start + n_valid] = g[:n_valid]
        start += n_valid
    check_finite(values, x, "f(x)")
    check_finite(grads, x, "grad f(x)")
    return values, grads


def gradient_sensitivity(
    fun: Callable[[Any], Any],
    lower: Any,
    upper: Any,
    n: int,
    *,
    scalar: bool = False,
    names: Sequence[str] | None = None,
    method: Literal["sobol", "uniform"] = "sobol",
    seed: SeedLike = 0,
    chunk_size: int = 1024,
    scale: Any = None,
    quantiles: Sequence[float] = DEFAULT_QUANTILES,
    keep_samples: bool = False,
) -> GradientResult:
    """Gradient statistics and DGSM of f over the box ``[lower, upper]``.

    Args:
        fun: by default a batched value-and-gradient function
            ``(m, d) -> (values (m,), gradients (m, d))``; with ``scalar=True`` a scalar JAX
            function of one point ``(d,) -> ()``, wrapped by :func:`batched_value_and_grad`.
            Called on float64 NumPy chunks of ``min(chunk_size, n)`` rows (the last one padded,
            so a jitted function compiles once).
        lower, upper: the box, shape (d,), lower < upper.
        n: number of sample points, >= 2 (a power of 2 is recommended for ``'sobol'``).
        scalar: see ``fun``.
        names: d variable names (default ``x1 .. xd``).
        method: ``'sobol'`` (scrambled Sobol' points) or ``'uniform'`` (i.i.d. uniform).
        seed: int seed or JAX PRNG key of the sample.
        chunk_size: points per call (bounds memory).
        scale: optional shape (d,) positive factors; statistics are also reported for the
            derivatives with respect to u_i = x_i * scale_i, i.e. (df/dx_i) / scale_i
            (e.g. the study's B * 1e4 and C * 1e2).
        quantiles: probabilities in [0, 1] for the quantiles.
        keep_samples: keep the points, values and gradients in the result.

    Returns:
        A :class:`GradientResult`.
    """
    lo, hi = as_box(lower, upper)
    d = lo.size
    n = check_n(n, "n (number of sample points)")
    chunk_size = check_chunk_size(chunk_size)
    var_names = as_names(names, d)
    levels = np.asarray(quantiles, dtype=np.float64)
    if levels.ndim != 1 or levels.size == 0 or np.any((levels < 0) | (levels > 1)):
        raise ValueError(f"quantiles must be a non-empty sequence in [0, 1]; got {quantiles!r}")
    scale_arr = None
    if scale is not None:
        scale_arr = np.asarray(scale, dtype=np.float64)
        if scale_arr.shape != (d,):
            raise ValueError(f"scale must have shape ({d},); got {scale_arr.shape}")
        if not np.all(np.isfinite(scale_arr) & (scale_arr > 0)):
            raise ValueError(f"scale must be finite and positive; got {scale_arr.tolist()}")

    int_seed = seed_to_int(seed)
    if method == "sobol":
        unit = sobol_unit(int_seed, n, d)
    elif method == "uniform":
        unit = np.random.default_rng(int_seed).random((n, d))
    else:
        raise ValueError(f"method must be 'sobol' or 'uniform'; got {method!r}")
    x = scale_to_box(unit, lo, hi)

    vg = batched_value_and_grad(fun) if scalar else fun
    values, grads = _evaluate(vg, x, chunk_size)

    var = float(np.var(values, ddof=1))
    if var <= 0.0:
        raise ValueError("f is constant on the sample (zero variance): the DGSM bound is undefined")
    sq = grads**2
    nu = sq.mean(axis=0)
    bound = nu * (hi - lo) ** 2 / (math.pi**2 * var)

    return GradientResult(
        names=var_names,
        lower=lo,
        upper=hi,
        n_samples=n,
        method=method,
        raw=GradientStats.from_samples(grads, levels),
        scale=scale_arr,
        scaled=None if scale_arr is None else GradientStats.from_samples(grads / scale_arr, levels),
        dgsm=nu,
        dgsm_stderr=sq.std(axis=0, ddof=1) / math.sqrt(n),
        total_index_bound=bound,
        output_mean=float(values.mean()),
        output_variance=var,
        points=x if keep_samples else None,
        values=values if keep_samples else None,
        gradients=grads if keep_samples else None,
    )
