"""Variance-based (Sobol') global sensitivity indices of a batched function on a box.

Design (Saltelli 2010): a scrambled Sobol' sequence in 2d dimensions, N points, split into two
base matrices A and B (N, d); AB_i is A with its column i taken from B. The N (d + 2) points are
evaluated as batched calls of ``f: (m, d) -> (m,)`` in chunks of bounded size.

Estimators, with every output first centred by the mean of all N (d + 2) evaluations and
``Var = var([f_A, f_B])`` (population variance of the 2N base outputs), exactly as
``SALib.analyze.sobol.analyze`` does (SALib standardises the outputs, which changes nothing but
the centring, and centring is what the first-order estimator needs):

- first order (Saltelli et al. 2010):  S_i  = mean(f_B (f_ABi - f_A)) / Var
- total order (Jansen 1999):           S_Ti = mean((f_A - f_ABi)^2) / 2 / Var

Confidence intervals come from a bootstrap over the N base rows (the rows of A, B and every AB_i
are resampled together); the half-width is ``z * std(bootstrap estimates)`` with ``z`` the
normal quantile of the confidence level, as SALib's ``S1_conf`` / ``ST_conf``. With the same
bootstrap seed the resampling indices equal SALib's, so the half-widths match SALib's too.

References: A. Saltelli et al., Comput. Phys. Commun. 181 (2010) 259-270; M. J. W. Jansen,
Comput. Phys. Commun. 117 (1999) 35-43.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import norm

from baxter_jax.sensitivity._common import (
    SeedLike,
    as_box,
    as_names,
    check_chunk_size,
    check_finite,
    check_n,
    evaluate_in_chunks,
    scale_to_box,
    seed_to_int,
    sobol_unit,
)

__all__ = ["Design", "SobolResult", "sobol_analyze", "sobol_design", "sobol_indices"]


@dataclass(frozen=True, eq=False)
class Design:
    """A Saltelli sample design on a box.

    Attributes:
        A: first base matrix, shape (N, d), in the units of the box.
        B: second base matrix, shape (N, d).
        AB: shape (d, N, d); ``AB[i]`` is ``A`` with column i replaced by ``B[:, i]``.
        lower, upper: the box, shape (d,).
        seed: the integer seed of the scrambled Sobol' sequence.
    """

    A: np.ndarray
    B: np.ndarray
    AB: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    seed: int

    @property
    def n_base(self) -> int:
        """N, the number of base rows."""
        return self.A.shape[0]

    @property
    def n_vars(self) -> int:
        """d, the number of input variables."""
        return self.A.shape[1]

    @property
    def n_evaluations(self) -> int:
        """N (d + 2), the number of function evaluations the design needs."""
        return self.n_base * (self.n_vars + 2)

    def points(self) -> np.ndarray:
        """All evaluation points stacked as ``[A; B; AB_1; ...; AB_d]``, shape (N (d + 2), d)."""
        return np.concatenate([self.A, self.B, self.AB.reshape(-1, self.n_vars)], axis=0)

    def split(self, values: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Split outputs ordered as :meth:`points` into ``(f_A (N,), f_B (N,), f_AB (N, d))``.

        Column i of ``f_AB`` holds ``f(AB_i)``.
        """
        y = np.asarray(values, dtype=np.float64)
        if y.shape != (self.n_evaluations,):
            raise ValueError(
                f"expected {self.n_evaluations} outputs (N (d + 2) with N = {self.n_base}, "
                f"d = {self.n_vars}) of shape ({self.n_evaluations},); got shape {y.shape}"
            )
        n = self.n_base
        return y[:n], y[n : 2 * n], y[2 * n :].reshape(self.n_vars, n).T


@dataclass(frozen=True, eq=False)
class SobolResult:
    """First- and total-order Sobol' indices with bootstrap confidence intervals.

    Attributes:
        names: variable names, length d.
        first_order: S_i, shape (d,) (dimensionless).
        total: S_Ti, shape (d,).
        first_order_conf, total_conf: CI half-widths, shape (d,) (SALib's ``S1_conf``).
        first_order_ci, total_ci: ``(low, high) = estimate -/+ half-width``, shape (d, 2).
        confidence: confidence level of the intervals, e.g. 0.95.
        n_bootstrap: number of bootstrap resamples.
        n_base: N, the number of base rows.
        n_evaluations: total function evaluations, N (d + 2).
        output_mean: mean of all evaluations (units of f).
        output_variance: Var used to normalise, population variance of ``[f_A, f_B]``
            (units of f squared).
    """

    names: tuple[str, ...]
    first_order: np.ndarray
    total: np.ndarray
    first_order_conf: np.ndarray
    total_conf: np.ndarray
    first_order_ci: np.ndarray
    total_ci: np.ndarray
    confidence: float
    n_bootstrap: int
    n_base: int
    n_evaluations: int
    output_mean: float
    output_variance: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (lists and floats only)."""
        return {
            "method": "sobol",
            "estimators": {"first_order": "Saltelli 2010", "total": "Jansen 1999"},
            "names": list(self.names),
            "first_order": self.first_order.tolist(),
            "total": self.total.tolist(),
            "first_order_conf": self.first_order_conf.tolist(),
            "total_conf": self.total_conf.tolist(),
            "first_order_ci": self.first_order_ci.tolist(),
            "total_ci": self.total_ci.tolist(),
            "confidence": float(self.confidence),
            "n_bootstrap": int(self.n_bootstrap),
            "n_base": int(self.n_base),
            "n_evaluations": int(self.n_evaluations),
            "output_mean": float(self.output_mean),
            "output_variance": float(self.output_variance),
        }


def sobol_design(key_or_seed: SeedLike, lower: Any, upper: Any, n: int) -> Design:
    """Build the Saltelli design: scrambled Sobol' points split into A, B and the AB_i.

    Args:
        key_or_seed: int seed or JAX PRNG key for the scrambling.
        lower, upper: the box, shape (d,), lower < upper.
        n: N, base rows; a power of 2 is recommended (otherwise a warning), N >= 2.

    Returns:
        A :class:`Design` with ``A``, ``B`` of shape (N, d) and ``AB`` of shape (d, N, d).
    """
    lo, hi = as_box(lower, upper)
    n = check_n(n, "n (base sample size N)")
    seed = seed_to_int(key_or_seed)
    d = lo.size
    u = sobol_unit(seed, n, 2 * d)
    a = scale_to_box(u[:, :d], lo, hi)
    b = scale_to_box(u[:, d:], lo, hi)
    ab = np.repeat(a[None], d, axis=0)
    idx = np.arange(d)
    ab[idx, :, idx] = b.T
    return Design(A=a, B=b, AB=ab, lower=lo, upper=hi, seed=seed)


def _first_order(ya: np.ndarray, yb: np.ndarray, yab: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Saltelli 2010 first-order estimator over axis 0 (inputs already centred)."""
    num = np.mean(yb * (yab - ya), axis=0)
    return np.divide(num, var, out=np.zeros_like(num), where=var > np.finfo(float).eps)


def _total_order(ya: np.ndarray, yab: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Jansen total-order estimator over axis 0."""
    num = 0.5 * np.mean((ya - yab) ** 2, axis=0)
    return np.divide(num, var, out=np.zeros_like(num), where=var > np.finfo(float).eps)


def sobol_analyze(
    f_A: Any,
    f_B: Any,
    f_AB: Any,
    *,
    names: Sequence[str] | None = None,
    n_bootstrap: int = 100,
    confidence: float = 0.95,
    seed: int = 1,
) -> SobolResult:
    """Sobol' indices from precomputed outputs of a Saltelli design.

    Args:
        f_A: f at the rows of A, shape (N,).
        f_B: f at the rows of B, shape (N,).
        f_AB: shape (N, d); column i holds f at the rows of AB_i.
        names: d variable names (default ``x1 .. xd``).
        n_bootstrap: bootstrap resamples of the N rows for the intervals (>= 2).
        confidence: confidence level in (0, 1).
        seed: bootstrap seed; the row indices are
            ``numpy.random.default_rng(seed).integers(N, size=(N, n_bootstrap))``, as SALib
            draws them for a non-zero seed.

    Returns:
        A :class:`SobolResult`.
    """
    ya = np.asarray(f_A, dtype=np.float64)
    yb = np.asarray(f_B, dtype=np.float64)
    yab = np.asarray(f_AB, dtype=np.float64)
    if ya.ndim != 1:
        raise ValueError(f"f_A must have shape (N,); got {ya.shape}")
    n = check_n(ya.shape[0], "N (rows of f_A)")
    if yb.shape != (n,):
        raise ValueError(f"f_B must have shape (N,) = ({n},) like f_A; got {yb.shape}")
    if yab.ndim != 2 or yab.shape[0] != n or yab.shape[1] < 1:
        raise ValueError(f"f_AB must have shape (N, d) with N = {n}; got {yab.shape}")
    d = yab.shape[1]
    var_names = as_names(names, d)
    if isinstance(n_bootstrap, bool) or not isinstance(n_bootstrap, (int, np.integer)):
        raise TypeError(f"n_bootstrap must be an integer >= 2; got {n_bootstrap!r}")
    if n_bootstrap < 2:
        raise ValueError(f"n_bootstrap must be >= 2; got {n_bootstrap}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence}")
    for label, arr in (("f_A", ya), ("f_B", yb), ("f_AB", yab)):
        check_finite(arr, None, label)

    mean = float(np.mean(np.concatenate([ya, yb, yab.ravel()])))
    ya, yb, yab = ya - mean, yb - mean, yab - mean
    base = np.concatenate([ya, yb])
    if np.ptp(base) <= np.finfo(float).eps * max(1.0, abs(mean)):
        raise ValueError(
            "the outputs at A and B are constant (zero variance): Sobol' indices are undefined"
        )
    var = np.var(base)
    s1 = _first_order(ya[:, None], yb[:, None], yab, var)
    st = _total_order(ya[:, None], yab, var)

    rows = np.random.default_rng(seed).integers(n, size=(n, int(n_bootstrap)))
    ya_r, yb_r = ya[rows], yb[rows]
    var_r = np.var(np.concatenate([ya_r, yb_r], axis=0), axis=0)
    z = float(norm.ppf(0.5 + confidence / 2.0))
    s1_conf = np.empty(d)
    st_conf = np.empty(d)
    for i in range(d):
        yab_r = yab[rows, i]
        s1_conf[i] = z * _first_order(ya_r, yb_r, yab_r, var_r).std(ddof=1)
        st_conf[i] = z * _total_order(ya_r, yab_r, var_r).std(ddof=1)

    return SobolResult(
        names=var_names,
        first_order=s1,
        total=st,
        first_order_conf=s1_conf,
        total_conf=st_conf,
        first_order_ci=np.stack([s1 - s1_conf, s1 + s1_conf], axis=1),
        total_ci=np.stack([st - st_conf, st + st_conf], axis=1),
        confidence=float(confidence),
        n_bootstrap=int(n_bootstrap),
        n_base=n,
        n_evaluations=n * (d + 2),
        output_mean=mean,
        output_variance=float(var),
    )


def sobol_indices(
    f: Callable[[Any], Any],
    lower: Any,
    upper: Any,
    n: int,
    *,
    names: Sequence[str] | None = None,
    seed: SeedLike = 0,
    chunk_size: int = 4096,
    n_bootstrap: int = 100,
    confidence: float = 0.95,
    bootstrap_seed: int = 1,
) -> SobolResult:
    """First- and total-order Sobol' indices of ``f`` over the box ``[lower, upper]``.

    Args:
        f: batched function ``(m, d) -> (m,)`` (JAX or NumPy); it is called on float64 NumPy
            chunks of ``min(chunk_size, N (d + 2))`` rows (the last chunk padded to that size,
            so a jitted ``f`` compiles once). Its outputs must be finite.
        lower, upper: the box, shape (d,), lower < upper; inputs are uniform on it.
        n: N, base rows of the design (power of 2 recommended); N (d + 2) evaluations in all.
        names: d variable names (default ``x1 .. xd``).
        seed: int seed or JAX PRNG key of the scrambled Sobol' design.
        chunk_size: rows per call of ``f`` (bounds memory).
        n_bootstrap, confidence, bootstrap_seed: see :func:`sobol_analyze`.

    Returns:
        A :class:`SobolResult`.
    """
    design = sobol_design(seed, lower, upper, n)
    chunk_size = check_chunk_size(chunk_size)
    values = evaluate_in_chunks(f, design.points(), chunk_size, what="f")
    f_a, f_b, f_ab = design.split(values)
    return sobol_analyze(
        f_a,
        f_b,
        f_ab,
        names=names,
        n_bootstrap=n_bootstrap,
        confidence=confidence,
        seed=bootstrap_seed,
    )
