"""Shared helpers for the sensitivity module: input checks, seeding, box sampling, chunked calls.

Private: the public entry points live in ``sobol.py`` and ``gradient.py``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from scipy.stats import qmc

from baxter_jax.util.batching import padded_chunks

SeedLike = int | jax.Array


def as_box(lower: Any, upper: Any) -> tuple[np.ndarray, np.ndarray]:
    """Check and return a box as two float64 arrays of shape (d,) with lower < upper."""
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    if lo.ndim != 1 or hi.ndim != 1:
        raise ValueError(
            f"lower and upper must be 1-D arrays of shape (d,); got shapes {lo.shape} and {hi.shape}"
        )
    if lo.shape != hi.shape:
        raise ValueError(f"lower and upper must have the same shape; got {lo.shape} and {hi.shape}")
    if lo.size == 0:
        raise ValueError("the box has no variables (d = 0)")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"box bounds must be finite; got lower={lo}, upper={hi}")
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"box must satisfy lower < upper for every variable; variable {i} has "
            f"lower={lo[i]!r} >= upper={hi[i]!r} (bad indices: {bad.tolist()})"
        )
    return lo, hi


def as_names(names: Sequence[str] | None, d: int) -> tuple[str, ...]:
    """Return ``d`` variable names (default ``x1 .. xd``), checking the count."""
    if names is None:
        return tuple(f"x{i + 1}" for i in range(d))
    out = tuple(str(n) for n in names)
    if len(out) != d:
        raise ValueError(f"expected {d} variable names, got {len(out)}: {out}")
    return out


def check_n(n: int, what: str = "n") -> int:
    """Check a sample count is an integer >= 2."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"{what} must be an integer >= 2; got {n!r}")
    if n < 2:
        raise ValueError(f"{what} must be >= 2; got {n}")
    return int(n)


def check_chunk_size(chunk_size: int) -> int:
    """Check a chunk size is a positive integer."""
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)):
        raise TypeError(f"chunk_size must be a positive integer; got {chunk_size!r}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1; got {chunk_size}")
    return int(chunk_size)


def seed_to_int(key_or_seed: SeedLike) -> int:
    """Turn an int seed or a JAX PRNG key (typed or legacy uint32[2]) into a non-negative int."""
    if isinstance(key_or_seed, (bool, np.bool_)):
        raise TypeError(f"seed must be an int or a JAX PRNG key; got {key_or_seed!r}")
    if isinstance(key_or_seed, (int, np.integer)):
        if key_or_seed < 0:
            raise ValueError(f"seed must be non-negative; got {key_or_seed}")
        return int(key_or_seed)
    if isinstance(key_or_seed, jax.Array):
        return int(jax.random.bits(key_or_seed, (), dtype=np.uint32))
    raise TypeError(f"seed must be an int or a JAX PRNG key; got {type(key_or_seed).__name__}")


def sobol_unit(seed: int, n: int, dim: int) -> np.ndarray:
    """Scrambled Sobol points in [0, 1)^dim, shape (n, dim), float64.

    A power-of-two ``n`` keeps the sequence's balance properties; any other ``n`` gives a
    warning (not an error).
    """
    engine = qmc.Sobol(d=dim, scramble=True, seed=seed)
    m = round(math.log2(n))
    if 2**m == n:
        return engine.random_base2(m)
    warnings.warn(
        f"n = {n} is not a power of 2: the Sobol sequence loses its balance properties and the "
        f"estimates converge more slowly; prefer n = {2 ** max(m, 1)} or {2 ** (m + 1)}",
        UserWarning,
        stacklevel=3,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return engine.random(n)


def scale_to_box(u: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Map points of the unit cube, shape (n, d), affinely onto the box [lower, upper]."""
    return lower + u * (upper - lower)


def check_finite(values: np.ndarray, points: np.ndarray | None, what: str) -> None:
    """Raise if any value is NaN or infinite, naming the first offending row (and its point)."""
    flat = values.reshape(values.shape[0], -1)
    bad = np.flatnonzero(~np.all(np.isfinite(flat), axis=1))
    if bad.size:
        j = int(bad[0])
        where = "" if points is None else f", x = {points[j].tolist()}"
        raise ValueError(
            f"{what} is not finite (NaN or inf) at {bad.size} of {values.shape[0]} rows; "
            f"first at row {j}{where}, value = {flat[j].tolist()}"
        )


def evaluate_in_chunks(
    f: Callable[[Any], Any], x: np.ndarray, chunk_size: int, what: str = "f"
) -> np.ndarray:
    """Evaluate a batched scalar function ``f: (m, d) -> (m,)`` over ``x`` (n, d) in chunks.

    Each chunk is pulled back to host memory as float64 before the next one starts, so device
    memory stays bounded by one chunk. Returns shape (n,); raises ``ValueError`` on a wrong
    output shape or on non-finite values.
    """
    out = np.empty(x.shape[0], dtype=np.float64)
    start = 0
    for chunk, n_valid in padded_chunks(x, chunk_size):
        y = np.asarray(f(chunk), dtype=np.float64)
        if y.shape != (chunk.shape[0],):
            raise ValueError(
                f"{what} must map a batch of shape (m, d) = {chunk.shape} to shape (m,) = "
                f"({chunk.shape[0]},); it returned shape {y.shape}"
            )
        out[start : start + n_valid] = y[:n_valid]
        start += n_valid
    check_finite(out, x, f"{what}(x)")
    return out
