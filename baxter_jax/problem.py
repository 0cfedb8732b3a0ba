"""The energy problem: 14 variables x = (B_1..7, C_1..7), a preset's box, and its penalties.

A formulation preset is a config (`Formulation`), not a code path:

- ``paper``: the study's box of Eqs. 11-15 only (docs/cost-and-constraints.md);
- ``paper-t5``: the rounded box B in [0.009, 0.025], C in [2.4, 4.1] that Table 5 suggests;
- ``strict``: the box of Eqs. 11-15 plus exact penalties for (a) torque saturation, (b) velocity
  limits and (c) arrival within 0.5 deg at t_f (docs/cost-and-constraints.md).

Strict penalties act on normalized violations, each zero exactly when its constraint holds:
``v_torque = sum_i max(0, max_t |tau_i| / tau_max_i - 1)``, ``v_velocity`` likewise with the
velocity limits, ``v_arrival = sum_i max(0, arrival_error_i / 0.5 deg - 1)``; the objective is
``E + w * sum_k (v_k + v_k**2)`` with ``w = penalty_weight_J`` (default 100 J). The linear part
makes the penalty exact: where ``w`` exceeds the constraints' Lagrange multipliers (the energy
saved per unit of normalized violation, well under 1 J near the box corner that ends short, so
100 J leaves a wide margin) the penalized minimum is the constrained one, i.e. feasible; the
quadratic part makes large violations steep. The objective is then the plain energy on feasible
points, so `fun` values are joules wherever the best point lies.

The optimizers scale the variables as B * 1e4 and C * 1e2 (the study's Eqs. 17-18).
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from baxter_jax import params
from baxter_jax.choices import PRESETS
from baxter_jax.energy import (
    Evaluator,
    constraint_violations,
    cpu_compiler_options,
    penalty,
)
from baxter_jax.optim import BoxProblem
from baxter_jax.util import sharding

__all__ = [
    "PRESETS",
    "Formulation",
    "check_box",
    "constraint_violations",
    "join",
    "make_problem",
    "objective",
    "penalty",
    "split",
]

PENALTY_WEIGHT_J = params.PENALTY_WEIGHT_J
VARIABLE_NAMES = tuple(f"B_{j}" for j in params.JOINT_NAMES) + tuple(
    f"C_{j}" for j in params.JOINT_NAMES
)
SCALE = np.array([params.B_SCALE] * params.N_JOINTS + [params.C_SCALE] * params.N_JOINTS)


@dataclasses.dataclass(frozen=True)
class Formulation:
    """A formulation preset: its box and whether (and how hard) the strict constraints penalize.

    Attributes:
        preset: 'paper', 'paper-t5' or 'strict'.
        penalty_weight_J: w of the strict penalty ``w * sum_k (v_k + v_k**2)`` (J per unit of
            normalized violation); unused by the box-only presets.
    """

    preset: str = "paper"
    penalty_weight_J: float = PENALTY_WEIGHT_J

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; expected one of {PRESETS}")
        w = self.penalty_weight_J
        if (
            isinstance(w, bool)
            or not isinstance(w, (int, float))
            or not (math.isfinite(w) and w > 0)
        ):
            raise ValueError(f"penalty_weight_J must be a positive finite number of J, got {w!r}")

    @property
    def penalized(self) -> bool:
        """Whether the torque, velocity and arrival constraints enter the objective."""
        return self.preset == "strict"

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (14,) of x = (B, C) in original units."""
        b_lo, b_hi, c_lo, c_hi = params.box_bounds(self.preset)
        return np.concatenate([b_lo, c_lo]), np.concatenate([b_hi, c_hi])


def split(x: Array) -> tuple[Array, Array]:
    """x (..., 14) -> B (..., 7), C (..., 7)."""
    return x[..., : params.N_JOINTS], x[..., params.N_JOINTS :]


def join(B: Array, C: Array) -> Array:
    """B (..., 7), C (..., 7) -> x (..., 14)."""
    return jnp.concatenate([jnp.asarray(B), jnp.asarray(C)], axis=-1)


def objective(
    evaluator: Evaluator, formulation: Formulation, x: Array, *, gradient: bool = False
) -> Array:
    """Objective (J) at points x (..., 14): the energy, plus the penalty under 'strict' (pure).

    ``gradient``: evaluate it the way that is faster to differentiate (`Evaluator.report`)."""
    report = evaluator.report(*split(x), gradient=gradient)
    if formulation.penalized:
        return report.energy_J + penalty(report, formulation.penalty_weight_J)
    return report.energy_J


def _chunked(
    fn: Callable[[Array], tuple[Array, ...]],
    x: Array,
    size: int,
    mesh: jax.sharding.Mesh | None = None,
) -> tuple[Array, ...]:
    """fn over the rows of x (n, d) as ``lax.map`` over chunks of ``size`` rows (memory bounded).

    The last chunk is padded by repeating the last row (finite values, discarded afterwards), so
    a single compiled chunk body serves every batch size. With a ``mesh`` each chunk has a
    multiple of the device count rows, constrained to the batch sharding, so XLA partitions the
    chunk body over the devices.
    """
    n = x.shape[0]
    size = sharding.chunk_rows(n, max(1, size), 1 if mesh is None else mesh.size)
    x, _ = sharding.pad_to_multiple(x, size)
    n_chunks = x.shape[0] // size

    def body(xs: Array) -> tuple[Array, ...]:
        if mesh is not None:
            xs = jax.lax.with_sharding_constraint(xs, sharding.batch_sharding(mesh))
        return fn(xs)

    if n_chunks == 1:
        out = body(x)
    else:
        out = jax.lax.map(body, x.reshape(n_chunks, size, x.shape[1]))
        out = tuple(a.reshape((n_chunks * size,) + a.shape[2:]) for a in out)
    return tuple(a[:n] for a in out)


def check_box(box: tuple[Any, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A box of one's own, (lower, upper) of x = (B_1..7, C_1..7), each (14,), validated.

    Raises ``ValueError`` naming the offending entry: not finite, lower >= upper, B <= 0 or
    C < 2 anywhere in the box (the S-curve is undefined or its acceleration unbounded there).
    """
    try:
        lower, upper = (np.asarray(v, dtype=np.float64) for v in box)
    except (TypeError, ValueError):
        raise ValueError(
            f"box must be a pair (lower, upper) of 14 numbers each, got {box!r}"
        ) from None
    d = 2 * params.N_JOINTS
    if lower.shape != (d,) or upper.shape != (d,):
        raise ValueError(f"box bounds need shape (14,) each, got {lower.shape} and {upper.shape}")
    for i, name in enumerate(VARIABLE_NAMES):
        lo, hi = lower[i], upper[i]
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"box: {name} needs finite lower < upper, got [{lo}, {hi}]")
        if name.startswith("B_") and lo <= 0:
            raise ValueError(f"box: {name} must stay > 0, got lower bound {lo}")
        if name.startswith("C_") and lo < 2:
            raise ValueError(f"box: {name} must stay >= 2, got lower bound {lo}")
    return lower, upper


# The objective functions of each evaluator, one set per (penalty, chunk sizes): problems that
# differ only in their box share them, so the optimizers' jitted steps (cached per problem
# structure, with the box a traced input, see `optim.base.problem_jit`) compile once for all
# such problems ('paper' and 'paper-t5', a strict problem's relaxation, boxes of one's own).
_FUNCTIONS: weakref.WeakKeyDictionary[Evaluator, dict[tuple[Any, ...], _Functions]] = (
    weakref.WeakKeyDictionary()
)


@dataclasses.dataclass(frozen=True)
class _Functions:
    """The batched objective functions of one (evaluator, penalty, chunk sizes): ``fun`` and
    ``value_and_grad`` of the problem, and for a penalized one ``staged``, the pair
    ``(fun(x, relaxed), value_and_grad(x, relaxed))`` of both stages of a two-stage run."""

    fun: Callable[[Array], Array]
    value_and_grad: Callable[[Array], tuple[Array, Array]]
    staged: tuple[Callable[..., Array], Callable[..., tuple[Array, Array]]] | None


def _batched(
    evaluator: Evaluator, single: Callable[[Array, bool], Array], size: int, grad_size: int
) -> tuple[Callable[[Array], Array], Callable[[Array], tuple[Array, Array]]]:
    """``fun`` (n, 14) -> (n,) and ``value_and_grad`` of one point's objective ``single(x,
    gradient)``, each chunked (:func:`_chunked`); the gradient in the evaluator's mode."""

    def differentiated(x: Array) -> Array:
        return single(x, True)

    def fun(x: Array) -> Array:
        return _chunked(
            lambda xs: (jax.vmap(lambda y: single(y, False))(xs),), x, size, evaluator.mesh
        )[0]

    if evaluator.grad_mode == "forward":  # jacfwd over the 14 variables: no stored residuals

        def single_value_and_grad(x: Array) -> tuple[Array, Array]:
            grad, value = jax.jacfwd(lambda y: (differentiated(y),) * 2, has_aux=True)(x)
            return value, grad

    else:
        single_value_and_grad = jax.value_and_grad(differentiated)

    def value_and_grad(x: Array) -> tuple[Array, Array]:
        return _chunked(jax.vmap(single_value_and_grad), x, grad_size, evaluator.mesh)

    return fun, value_and_grad


def _objective_functions(
    evaluator: Evaluator, formulation: Formulation, size: int, grad_size: int
) -> _Functions:
    """The functions of :func:`make_problem` (cached per evaluator). The objective reads only
    whether the formulation penalizes and its weight, so formulations equal in those share one
    set."""
    weight = formulation.penalty_weight_J if formulation.penalized else None
    cached = _FUNCTIONS.setdefault(evaluator, {})
    key = (weight, size, grad_size)
    if key in cached:
        return cached[key]

    def single(x: Array, gradient: bool) -> Array:
        return objective(evaluator, formulation, x, gradient=gradient)

    staged = None
    if weight is not None:
        # Both stages of a two-stage run in one traced function: the energy, plus the penalty
        # unless `relaxed` (a traced bool; the penalty under `lax.cond`, so the relaxed stage
        # neither computes it nor differentiates it). `energy + 0` is the energy, so each stage
        # is its own problem's objective; XLA may fuse the program otherwise, so its values and
        # gradients equal that problem's to rounding (tested), not always bit for bit.
        def staged_single(x: Array, gradient: bool, relaxed: Array) -> Array:
            report = evaluator.report(*split(x), gradient=gradient)
            extra = jax.lax.cond(
                relaxed,
                lambda r: jnp.zeros_like(r.energy_J),
                lambda r: penalty(r, weight),
                report,
            )
            return report.energy_J + extra

        def stage(relaxed: Array) -> tuple[Callable[[Array], Array], Callable[..., Any]]:
            return _batched(evaluator, lambda y, g: staged_single(y, g, relaxed), size, grad_size)

        staged = (
            lambda x, relaxed: stage(relaxed)[0](x),
            lambda x, relaxed: stage(relaxed)[1](x),
        )

    cached[key] = _Functions(*_batched(evaluator, single, size, grad_size), staged)
    return cached[key]


def make_problem(
    preset: str | Formulation = "paper",
    evaluator: Evaluator | None = None,
    *,
    box: tuple[Any, Any] | None = None,
    penalty_weight_J: float = PENALTY_WEIGHT_J,
    chunk_size: int | None = None,
    grad_chunk_size: int | None = None,
) -> BoxProblem:
    """The energy problem of a preset as a batched :class:`~baxter_jax.optim.BoxProblem`.

    Variables x = (B_1..7, C_1..7) (14,), scale (1e4 x 7, 1e2 x 7), box of the preset.
    ``fun`` (n, 14) -> (n,) objective in J and ``value_and_grad`` (n, 14) -> ((n,), (n, 14))
    (exact gradient in original variables, reverse mode or the evaluator's ``grad_mode``) are
    jit-traceable; each runs as
    ``lax.map`` over chunks of ``vmap`` (chunk sizes default to the evaluator's ``chunk_size``
    and ``grad_chunk_size``), each chunk's gradient complete inside the map body, so memory is
    bounded at any batch size. Jitted optimizer steps use the backend's ``cpu_compiler_options``.
    On an evaluator with several devices each chunk is split over its mesh (data parallel).

    Args:
        preset: 'paper', 'paper-t5', 'strict', or a :class:`Formulation`.
        evaluator: the model, task (the move) and numerics; default ``Evaluator()``.
        box: (lower, upper) of x, each (14,), instead of the preset's box (:func:`check_box`).
        penalty_weight_J: strict penalty weight (ignored when ``preset`` is a Formulation).
        chunk_size, grad_chunk_size: candidates per chunk of ``fun`` / ``value_and_grad``.
    """
    formulation = (
        preset
        if isinstance(preset, Formulation)
        else Formulation(preset, penalty_weight_J=penalty_weight_J)
    )
    evaluator = evaluator or Evaluator()
    for name, value in (("chunk_size", chunk_size), ("grad_chunk_size", grad_chunk_size)):
        if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    size = int(chunk_size or evaluator.chunk_size)
    grad_size = int(grad_chunk_size or evaluator.grad_chunk_size)

    functions = _objective_functions(evaluator, formulation, size, grad_size)
    lower, upper = formulation.bounds() if box is None else check_box(box)
    relaxation = None
    if formulation.penalized:  # the same box without the penalty: the energy alone ('paper')
        relaxation = make_problem(
            "paper", evaluator, box=(lower, upper), chunk_size=size, grad_chunk_size=grad_size
        )
    return BoxProblem(
        lower,
        upper,
        functions.fun,
        value_and_grad=functions.value_and_grad,
        scale=SCALE,
        names=VARIABLE_NAMES,
        compiler_options=cpu_compiler_options(evaluator.backend),
        relaxation=relaxation,
        staged=functions.staged,
        dtype=evaluator.dtype,
    )
