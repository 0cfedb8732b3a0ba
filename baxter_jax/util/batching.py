"""Row batches: padding to a multiple and fixed-size chunks, so one compiled function serves any n.

Padding repeats the last row, which keeps every padded lane finite; callers drop it with ``[:n]``.
"""

from __future__ import annotations

from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np


def pad_to_multiple(x: np.ndarray | jax.Array, k: int) -> tuple[np.ndarray | jax.Array, int]:
    """Pad rows of x (n, ...) to a multiple of k by repeating the last row; returns (x, n).

    numpy in, numpy out; jax (also traced) in, jax out. The repeated row keeps every padded lane
    finite; drop it with ``[:n]``.
    """
    if int(k) != k or k < 1:
        raise ValueError(f"pad_to_multiple needs a positive integer k, got {k!r}")
    n = x.shape[0]
    if n == 0:
        raise ValueError("pad_to_multiple needs at least one row to repeat, got shape (0, ...)")
    pad = -n % int(k)
    if pad:
        xp = np if isinstance(x, np.ndarray) else jnp
        x = xp.concatenate([x, xp.repeat(x[-1:], pad, axis=0)])
    return x, n


def chunk_rows(n: int, chunk_size: int, n_devices: int = 1) -> int:
    """Rows per chunk for n rows: at most ``chunk_size``, and a multiple of ``n_devices``.

    ``chunk_size`` counts the whole chunk (all devices together), so memory stays bounded: the
    result is ``min(n rounded up, chunk_size rounded down)`` to multiples of ``n_devices``, and at
    least ``n_devices`` (one row per device) when ``chunk_size < n_devices``.
    """
    k = int(n_devices)
    cap = max(k, chunk_size // k * k)
    return min(cap, -(-max(n, 1) // k) * k)


def bucket_rows(n: int, chunk_size: int, smallest: int = 64) -> int:
    """Rows to pad n rows to, so that few compiled shapes serve every n: up to ``chunk_size``,
    the smallest power of two from ``smallest`` that holds n (never more than ``chunk_size``);
    beyond it, a multiple of ``chunk_size`` (whole chunks).

    A handful of rows (a record, an optimizer's report) then runs as ``smallest`` rows, not as a
    GPU-sized chunk of thousands; where ``chunk_size <= smallest`` (the CPU) every n up to it
    pads to ``chunk_size`` as before.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"bucket_rows needs a positive row count, got {n!r}")
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"bucket_rows needs a positive integer chunk_size, got {chunk_size!r}")
    if n >= chunk_size:
        return -(-n // chunk_size) * chunk_size
    size = max(1, min(int(smallest), chunk_size))
    while size < n:
        size *= 2
    return min(size, chunk_size)


def padded_chunks(x: np.ndarray, chunk_size: int) -> Iterator[tuple[np.ndarray, int]]:
    """Yield ``(chunk, n_valid)``: row chunks of ``x`` (n, d), the last one padded.

    Every chunk has the same number of rows (``min(chunk_size, n)``) so that a jitted function
    compiles once; the padding repeats the last row and ``n_valid`` says how many rows are real.
    """
    n = x.shape[0]
    size = min(chunk_size, n)
    for start in range(0, n, size):
        chunk, n_valid = pad_to_multiple(x[start : start + size], size)
        yield chunk, n_valid
