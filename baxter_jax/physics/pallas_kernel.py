"""The whole time loop of the energy report as one fused Pallas kernel, and its adjoint kernel.

The XLA fast path (:mod:`baxter_jax.physics.timeloop`) is memory-bound: every iteration's fusions
pass (chunk x block) intermediates through device memory, and its reverse pass stores residuals
per point. Here one program of the kernel owns a block of candidates, one lane per candidate; the
S-curve of each candidate is generated on chip from its 14 coefficients and its move, every
sample's inverse dynamics (:func:`~baxter_jax.physics.rnea.inverse_dynamics`, the same
elementwise function the XLA path uses, on vectors of the block) runs in registers inside a
``lax.fori_loop`` over the time grid, and only the per-candidate sums and maxima leave the chip:

- the time integral of the power over the unit grid s in [0, 1] (trapezoid weights), summed with
  Kahan compensation so that float32 keeps the float64 energy to ~1e-6 over 1201 samples;
- the peaks of |tau| and |qd| with NaN carried (a NaN anywhere makes the peak NaN, as
  :func:`~baxter_jax.physics.timeloop.peak_abs`), and the sample index where each peak sits.

The gradient is a ``jax.custom_vjp`` (Pallas kernels are not differentiable): the backward kernel
runs the same loop again, and at every sample takes ``jax.vjp`` of the per-sample function in
registers, with the cotangent ``w_s * dL/dE`` of the energy and, at the stored peak samples only,
those of the peaks (the derivative of a maximum is that of its argument where it is reached). The
trajectory is analytic in (B, C, move), so nothing is stored across time. Which inputs need a
cotangent (the move or only B, C) and which outputs carry one (the energy alone or the peaks too)
are read from ``custom_vjp``'s symbolic zeros, so each case compiles the adjoint it needs.

Leading batch shapes (and ``jax.vmap``, through ``jax.custom_batching.custom_vmap``) are folded
into one axis of candidates, so a ``vmap`` over single candidates, as the optimizers write it,
still fills the kernel's blocks. On the GPU the kernel is lowered through Triton; elsewhere it runs
in Pallas' interpreter (a correctness path for tests: the CPU keeps the XLA time loop).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array
from jax.experimental import pallas as pl

from baxter_jax.physics import rnea, trajectory

__all__ = ["KernelConfig", "time_integrals"]

N_JOINTS = 7
# rows of the packed input: B (7), C (7), start (7), end (7), t_f (1)
_B, _C, _START, _END, _TF = 0, 7, 14, 21, 28
_N_IN = 29
_N_COEF = 14  # the rows that are differentiated when the move is a constant


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Static settings of the kernel (hashable: one compilation per config and shape).

    chain: the arm (:func:`~baxter_jax.physics.rnea.chain_from_model`); n_samples: uniform samples
    of [0, t_f] including both ends; energy_measure: 'abs' or 'positive'; block: candidates per
    program (a power of 2 for Triton); num_warps: Triton warps per program; interpret: run in
    Pallas' interpreter (None: when the default backend is not a GPU).
    """

    chain: rnea.Chain
    n_samples: int
    energy_measure: str = "abs"
    block: int = 128
    num_warps: int = 4
    grad_block: int = 128
    grad_num_warps: int = 4
    interpret: bool | None = None

    def __post_init__(self) -> None:
        if self.energy_measure not in ("abs", "positive"):
            raise ValueError(
                f"unknown energy measure {self.energy_measure!r}; expected 'abs' or 'positive'"
            )
        if int(self.n_samples) != self.n_samples or self.n_samples < 2:
            raise ValueError(f"n_samples must be an integer >= 2, got {self.n_samples}")
        for name in ("block", "grad_block", "num_warps", "grad_num_warps"):
            v = getattr(self, name)
            if int(v) != v or v < 1 or v & (v - 1):
                raise ValueError(f"{name} must be a positive power of 2, got {v}")

    def interpreted(self) -> bool:
        if self.interpret is not None:
            return self.interpret
        return jax.default_backend() not in ("gpu", "cuda", "rocm")


# ---- the per-sample function (vectors of one block of candidates) -------------------------------


def _sample_time(i: Array, n_samples: int, dtype) -> tuple[Array, Array]:
    """Grid point s_i = i / (T - 1) in [0, 1] (the last exactly 1) and its trapezoid weight."""
    ds = 1.0 / (n_samples - 1)
    last = i == n_samples - 1
    s = jnp.where(last, 1.0, i.astype(dtype) * ds).astype(dtype)
    # arithmetic, not a select: the Triton lowering mistypes a select of two scalar constants
    w = ds - (0.5 * ds) * ((i == 0) | last).astype(dtype)
    return s, w


def _point(cfg: KernelConfig, s: Array, x: list[Array], peaks: bool = True) -> list[Array]:
    """Power (the energy measure's integrand), |tau| and |qd| of 7 joints at grid point s.

    ``x``: the 29 input rows of a block, each (block,). Returns 7 (or 21 with ``peaks``) vectors.
    """
    t = s * x[_TF]
    q, qd, qdd = zip(
        *(
            trajectory.s_curve(x[_B + j], x[_C + j], t, x[_START + j], x[_END + j])
            for j in range(N_JOINTS)
        )
    )
    tau = rnea.inverse_dynamics(cfg.chain, q, qd, qdd, jnp.cos, jnp.sin)
    tau = [jnp.broadcast_to(jnp.asarray(v, t.dtype), t.shape) for v in tau]
    power = [tau[j] * qd[j] for j in range(N_JOINTS)]
    if cfg.energy_measure == "abs":
        power = [jnp.abs(p) for p in power]
    else:
        power = [jnp.maximum(p, 0.0) for p in power]
    if not peaks:
        return power
    return power + [jnp.abs(v) for v in tau] + [jnp.abs(v) for v in qd]


def _kahan(total: Array, comp: Array, term: Array) -> tuple[Array, Array]:
    """One step of Kahan's compensated sum: (total, compensation) after adding term."""
    y = term - comp
    new = total + y
    return new, (new - total) - y


def _nan_maximum(a: Array, b: Array) -> Array:
    return jnp.where(jnp.isnan(a) | jnp.isnan(b), jnp.nan, jnp.maximum(a, b))


# ---- the kernels ------------------------------------------------------------------------------


def _forward_kernel(cfg: KernelConfig, x_ref, out_ref, arg_ref) -> None:
    """out rows: integral of power over s (7), peak |tau| (7), peak |qd| (7); arg: peak samples."""
    x = [x_ref[k] for k in range(_N_IN)]
    dtype = x[0].dtype
    zero = jnp.zeros_like(x[0])
    izero = jnp.zeros(x[0].shape, jnp.int32)
    n = N_JOINTS

    def body(i, carry):
        total, comp, peak, arg = carry
        s, w = _sample_time(i, cfg.n_samples, dtype)
        values = _point(cfg, s, x)
        total, comp = (
            list(v) for v in zip(*(_kahan(total[j], comp[j], w * values[j]) for j in range(n)))
        )
        a = values[n:]
        arg = [jnp.where(a[k] > peak[k], i, arg[k]) for k in range(2 * n)]
        peak = [_nan_maximum(peak[k], a[k]) for k in range(2 * n)]
        return total, comp, peak, arg

    init = ([zero] * n, [zero] * n, [zero] * (2 * n), [izero] * (2 * n))
    total, _, peak, arg = jax.lax.fori_loop(0, cfg.n_samples, body, init)
    for k, v in enumerate(total + peak):
        out_ref[k] = v
    for k, v in enumerate(arg):
        arg_ref[k] = v


def _backward_kernel(
    cfg: KernelConfig, peaks: bool, n_diff: int, x_ref, g_ref, arg_ref, dx_ref
) -> None:
    """dx rows: the cotangents of the first ``n_diff`` input rows (the rest are written as 0)."""
    x = [x_ref[k] for k in range(_N_IN)]
    n_out = 3 * N_JOINTS if peaks else N_JOINTS
    g = [g_ref[k] for k in range(n_out)]
    arg = [arg_ref[k] for k in range(2 * N_JOINTS)] if peaks else []
    dtype = x[0].dtype
    zero = jnp.zeros_like(x[0])
    n = N_JOINTS

    def body(i, carry):
        total, comp = carry
        s, w = _sample_time(i, cfg.n_samples, dtype)

        def f(*diff):
            return _point(cfg, s, list(diff) + x[n_diff:], peaks)

        _, vjp = jax.vjp(f, *x[:n_diff])
        ct = [w * g[j] for j in range(n)]
        if peaks:
            ct += [jnp.where(i == arg[k], g[n + k], 0.0).astype(dtype) for k in range(2 * n)]
        terms = vjp(ct)
        total, comp = (
            list(v) for v in zip(*(_kahan(total[k], comp[k], terms[k]) for k in range(n_diff)))
        )
        return total, comp

    total, _ = jax.lax.fori_loop(0, cfg.n_samples, body, ([zero] * n_diff, [zero] * n_diff))
    for k in range(_N_IN):
        dx_ref[k] = total[k] if k < n_diff else zero


def _compiler_params(num_warps: int):
    from jax.experimental.pallas import triton as pltriton

    return pltriton.CompilerParams(num_warps=num_warps, num_stages=1)


def _run(
    name: str,
    kernel,
    inputs: list[Array],
    out_rows: list[tuple[int, object]],
    block: int,
    warps: int,
    interpret: bool,
) -> list[Array]:
    """pallas_call over blocks of candidates of (rows, N) inputs; N is padded to whole blocks.

    Each input goes in as (programs, rows, block), one contiguous tile per program, so the
    kernel's addressing (and its Triton code) does not depend on N: only the grid does.
    """
    n = inputs[0].shape[1]
    if interpret:  # no power-of-2 blocks needed, and no padding work for small test batches
        block = min(block, n)
    pad = -n % block
    if pad:  # repeat the last candidate: every lane stays finite
        inputs = [jnp.pad(a, ((0, 0), (0, pad)), mode="edge") for a in inputs]
    programs = (n + pad) // block
    tiles = [a.reshape(a.shape[0], programs, block).transpose(1, 0, 2) for a in inputs]
    spec = lambda rows: pl.BlockSpec((None, rows, block), lambda i: (i, 0, 0))
    outs = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct((programs, rows, block), dt) for rows, dt in out_rows],
        grid=(programs,),
        in_specs=[spec(a.shape[0]) for a in inputs],
        out_specs=[spec(rows) for rows, _ in out_rows],
        interpret=interpret,
        compiler_params=None if interpret else _compiler_params(warps),
        name=name,
    )(*tiles)
    return [o.transpose(1, 0, 2).reshape(o.shape[1], -1)[:, :n] for o in outs]


# ---- batching: any leading shape, and vmap, folded into one axis of candidates ------------------


def _fold(fn: Callable) -> Callable:
    """``fn`` on (rows, N) arrays -> the same on (..., rows) arrays of one leading shape (...).

    ``custom_vmap`` turns a vmap of the result into a larger leading shape (the mapped axis
    becomes more candidates) instead of Pallas' own rule, a grid axis of one candidate each.
    """

    @jax.custom_batching.custom_vmap
    def folded(*args):
        lead = args[0].shape[:-1]
        outs = fn(*(a.reshape(-1, a.shape[-1]).T for a in args))
        return tuple(o.T.reshape(*lead, o.shape[0]) for o in outs)

    @folded.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [
            a if b else jnp.broadcast_to(a, (axis_size, *a.shape)) for a, b in zip(args, in_batched)
        ]
        outs = folded(*args)
        return outs, tuple(True for _ in outs)

    return folded


@functools.cache
def _functions(cfg: KernelConfig):
    """The custom_vjp integral function of one config (cached: its kernels compile once)."""

    def forward_cols(b, c, s0, s1, tf):
        x = jnp.concatenate([b, c, s0, s1, tf])
        out, arg = _run(
            "baxter_report",
            functools.partial(_forward_kernel, cfg),
            [x],
            [(3 * N_JOINTS, x.dtype), (2 * N_JOINTS, jnp.int32)],
            cfg.block,
            cfg.num_warps,
            cfg.interpreted(),
        )
        return out[:7], out[7:14], out[14:], arg[:7], arg[7:]

    forward = _fold(forward_cols)

    def backward_for(peaks: bool, n_diff: int):
        def backward_cols(b, c, s0, s1, tf, gE, gT, gV, aT, aV):
            x = jnp.concatenate([b, c, s0, s1, tf])
            g = jnp.concatenate([gE, gT, gV]) if peaks else gE
            arg = jnp.concatenate([aT, aV])
            (dx,) = _run(
                "baxter_report_vjp",
                functools.partial(_backward_kernel, cfg, peaks, n_diff),
                [x, g, arg],
                [(_N_IN, x.dtype)],
                cfg.grad_block,
                cfg.grad_num_warps,
                cfg.interpreted(),
            )
            return dx[:7], dx[7:14], dx[14:21], dx[21:28], dx[28:]

        return _fold(backward_cols)

    backward = {(p, d): backward_for(p, d) for p in (False, True) for d in (_N_COEF, _N_IN)}

    @jax.custom_vjp
    def integrals(B, C, start, end, t_f):
        return forward(B, C, start, end, t_f)[:3]

    def fwd(B, C, start, end, t_f):
        values = [a.value for a in (B, C, start, end, t_f)]
        move = any(a.perturbed for a in (start, end, t_f))
        e, pt, pv, aT, aV = forward(*values)
        return (e, pt, pv), (values, aT, aV, _Static(move))

    def bwd(res, cts):
        values, aT, aV, static = res
        gE, gT, gV = cts
        zero = jnp.zeros_like(values[0])
        symbolic = lambda g: isinstance(g, jax.custom_derivatives.SymbolicZero)
        peaks = not (symbolic(gT) and symbolic(gV))
        gE, gT, gV = (zero if symbolic(v) else v for v in (gE, gT, gV))
        fn = backward[(peaks, _N_IN if static.move else _N_COEF)]
        dB, dC, d0, d1, dtf = fn(*values, gE, gT, gV, aT, aV)
        if not static.move:
            return dB, dC, None, None, None
        return dB, dC, d0, d1, dtf

    integrals.defvjp(fwd, bwd, symbolic_zeros=True)
    return integrals


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class _Static:
    move: bool


def time_integrals(
    cfg: KernelConfig, B: Array, C: Array, start_deg: Array, end_deg: Array, t_final_s: Array
) -> tuple[Array, Array, Array]:
    """Integral of the power over the unit grid (J/s: times t_f gives J), peak |tau| (N m) and
    peak |qd| (rad/s) of S-curves, each (..., 7); differentiable in every input (reverse mode).

    B, C, start_deg, end_deg: (..., 7); t_final_s: (...); leading shapes broadcast.
    """
    dtype = jnp.result_type(B, C)
    B, C, start, end = (jnp.asarray(a, dtype) for a in (B, C, start_deg, end_deg))
    t_f = jnp.asarray(t_final_s, dtype)
    lead = jnp.broadcast_shapes(B.shape[:-1], C.shape[:-1], start.shape[:-1], end.shape[:-1])
    lead = jnp.broadcast_shapes(lead, t_f.shape)
    B, C, start, end = (jnp.broadcast_to(a, (*lead, N_JOINTS)) for a in (B, C, start, end))
    t_f = jnp.broadcast_to(t_f, lead)[..., None]
    return _functions(cfg)(B, C, start, end, t_f)
