"""The fused fast path's time loop: the trajectory's reductions over time blocks of K samples.

The vectorized report evaluates every (candidate, sample) point of a chunk as one graph, which
XLA splits into a few kernels that pass (chunk x T) intermediates through device memory
(`benchmarks/roofline.py`: about 630 bytes per point). Here the T samples run in a
`lax.fori_loop` over blocks of K: each iteration computes q, qd, qdd, tau for (chunk x K) points
and folds them into running sums (the trapezoid weights) and maxima, so only (chunk x K) points
are ever live and the loop body fuses. Measured on one H200 (float32, 1e6 candidates in chunks of
131072, `benchmarks/time_loop.py`): K = 16-64 gives 1.65e6 trajectories/s against 3.8e5 for the
vectorized path in the same run. On the CPU the vectorized path is faster, so it stays the default
there. The loop body is a `jax.checkpoint`: reverse mode stores only each iteration's carry
(chunk x 7 x 3 numbers) and recomputes the block's points in the backward pass, so a gradient
also keeps only (chunk x K) points live instead of every block's residuals. Padding samples (the last block) repeat t_f with weight 0: they change neither the sums nor
the maxima.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["blocks", "peak_abs", "reduce_over_time"]


def peak_abs(x: Array, axis: int = -2) -> Array:
    """max |x| over ``axis``, NaN wherever an entry is NaN (at every batch size and device).

    XLA's vectorized CPU max-reduction drops NaN for batches of 8 or more (an all-NaN
    trajectory then peaks at -inf and passes every limit), so NaN is carried explicitly.
    """
    return jnp.where(jnp.any(jnp.isnan(x), axis=axis), jnp.nan, jnp.max(jnp.abs(x), axis=axis))


def _nan_maximum(a: Array, b: Array) -> Array:
    return jnp.where(jnp.isnan(a) | jnp.isnan(b), jnp.nan, jnp.maximum(a, b))


def blocks(times: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray]:
    """Time samples (T,) in blocks (n_blocks, K) and their trapezoid weights (s), padded with 0s."""
    if block < 1:
        raise ValueError(f"time block must be a positive number of samples, got {block}")
    n_t = times.size
    dt = (times[-1] - times[0]) / (n_t - 1)
    w = np.full(n_t, dt)
    w[0] = w[-1] = 0.5 * dt
    n_blocks = -(-n_t // block)
    pad = n_blocks * block - n_t
    t = np.concatenate([times, np.full(pad, times[-1])]).reshape(n_blocks, block)
    return t, np.concatenate([w, np.zeros(pad)]).reshape(n_blocks, block)


def reduce_over_time(
    point: Callable[[Array], tuple[Array, Array, Array]],
    t_blocks: Array,
    w_blocks: Array,
    batch_shape: tuple[int, ...],
    dtype,
) -> tuple[Array, Array, Array]:
    """Per-joint energy (J), peak |tau| (N m) and peak |qd| (rad/s), each (..., 7).

    ``point(t)`` maps a block of times (K,) to (power (W), tau, qd), each (..., K, 7), where power
    is already the energy measure's integrand (|tau qd| or its positive part).
    """
    shape = (*batch_shape, 7)

    @functools.partial(jax.checkpoint, prevent_cse=False)  # inside a loop CSE cannot hurt
    def body(i, carry):
        energy, peak_tau, peak_qd = carry
        power, tau, qd = point(t_blocks[i])
        energy = energy + jnp.einsum("k,...kj->...j", w_blocks[i], power)
        peak_tau = _nan_maximum(peak_tau, peak_abs(tau))
        peak_qd = _nan_maximum(peak_qd, peak_abs(qd))
        return energy, peak_tau, peak_qd

    zeros = jnp.zeros(shape, dtype)
    return jax.lax.fori_loop(0, t_blocks.shape[0], body, (zeros, zeros, zeros))
