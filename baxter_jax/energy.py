"""The cost: trajectory -> inverse dynamics -> power -> quadrature, plus the constraints of docs/cost-and-constraints.md.

`Evaluator` is built once (model, task, numerics) and offers two kinds of function:
- pure JAX functions of coefficient arrays (`joint_states`, `torques`, `report`, `energy`), which
  broadcast over any leading batch shape and work under `jit`, `vmap` and `grad`;
- host-side batch entry points (`evaluate`, `energy_and_grad`) that validate their input, run in
  memory-bounded chunks under `jit`, and return numpy arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from baxter_jax import params
from baxter_jax.choices import ENERGY_MEASURES
from baxter_jax.params import ArmParams
from baxter_jax.physics import pallas_kernel, rnea, timeloop, trajectory
from baxter_jax.physics.dynamics import BACKENDS, TorqueFn, torque_fn
from baxter_jax.physics.model import mj_model
from baxter_jax.util import sharding

DTYPES = {"float32": jnp.float32, "float64": jnp.float64}
PRECISIONS = ("highest", "high", "default")
GRAD_MODES = ("reverse", "forward")


@dataclasses.dataclass(frozen=True)
class Task:
    """A point-to-point move: start and end angles (deg, (7,)), duration t_f (s), time samples."""

    start_deg: tuple[float, ...] = params.START_DEG
    end_deg: tuple[float, ...] = params.END_DEG
    t_final_s: float = params.T_FINAL_S
    n_samples: int = params.N_SAMPLES

    def __post_init__(self) -> None:
        for name in ("start_deg", "end_deg"):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != params.N_JOINTS or not all(map(math.isfinite, values)):
                raise ValueError(f"Task.{name} needs {params.N_JOINTS} finite angles, got {values}")
            for joint, v, (lo, hi) in zip(params.JOINT_NAMES, values, params.JOINT_RANGE_DEG):
                if not lo <= v <= hi:
                    raise ValueError(
                        f"Task.{name}: joint {joint} at {v} deg is outside its range [{lo}, {hi}] deg"
                    )
            object.__setattr__(self, name, values)
        if not (math.isfinite(self.t_final_s) and self.t_final_s > 0):
            raise ValueError(
                f"Task.t_final_s must be a positive number of seconds, got {self.t_final_s}"
            )
        if int(self.n_samples) != self.n_samples or self.n_samples < 2:
            raise ValueError(f"Task.n_samples must be an integer >= 2, got {self.n_samples}")

    def times(self) -> np.ndarray:
        """Uniform time grid (n_samples,) in s from 0 to t_f."""
        return np.linspace(0.0, self.t_final_s, self.n_samples)


class EnergyReport(NamedTuple):
    """Per-candidate energy and constraint report; leading shape (...) of the coefficients."""

    energy_J: Array  # (...)
    energy_per_joint_J: Array  # (..., 7)
    peak_abs_torque_Nm: Array  # (..., 7)
    peak_abs_velocity_rad_s: Array  # (..., 7)
    arrival_error_deg: Array  # (..., 7)
    torque_limit_ok: Array  # (...) bool
    velocity_limit_ok: Array  # (...) bool
    arrival_ok: Array  # (...) bool

    @property
    def feasible(self) -> Array:
        """(...) bool: every strict constraint met and the energy finite (NaN is never feasible)."""
        xp = np if isinstance(self.energy_J, np.ndarray | np.generic | float) else jnp
        return (
            self.torque_limit_ok
            & self.velocity_limit_ok
            & self.arrival_ok
            & xp.isfinite(self.energy_J)
        )

    def to_columns(self) -> dict[str, np.ndarray]:
        """Flat 1-D numpy columns (one row per candidate), ready for ``pandas.DataFrame``.

        ``energy_J``, ``energy_J_s0`` ... ``energy_J_w2``, ``peak_abs_torque_Nm_s0`` ...,
        ``peak_abs_velocity_rad_s_s0`` ..., ``arrival_error_deg_s0`` ..., the three flags and
        ``feasible``; leading batch shapes are flattened in C order.
        """
        energy = np.asarray(self.energy_J)
        n = energy.size
        columns: dict[str, np.ndarray] = {"energy_J": energy.reshape(n)}
        for name, values in (
            ("energy_J", self.energy_per_joint_J),
            ("peak_abs_torque_Nm", self.peak_abs_torque_Nm),
            ("peak_abs_velocity_rad_s", self.peak_abs_velocity_rad_s),
            ("arrival_error_deg", self.arrival_error_deg),
        ):
            values = np.asarray(values).reshape(n, params.N_JOINTS)
            for j, joint in enumerate(params.JOINT_NAMES):
                columns[f"{name}_{joint}"] = values[:, j]
        for name in ("torque_limit_ok", "velocity_limit_ok", "arrival_ok", "feasible"):
            columns[name] = np.asarray(getattr(self, name)).reshape(n)
        return columns


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Move:
    """A point-to-point move as (traceable) arrays: the input of the pure functions below.

    start_deg, end_deg: (..., 7) joint angles in degrees; t_final_s: (...) duration in s. Leading
    shapes broadcast with each other and with the coefficients'. Under ``jit`` every field is a
    traced input, so different moves share one compilation and ``grad`` reaches them.
    """

    start_deg: Array
    end_deg: Array
    t_final_s: Array

    @classmethod
    def of(cls, task: Task | None = None, dtype: Any = None) -> Move:
        """The move of a :class:`Task` (default: the study's) as arrays of ``dtype``."""
        task = task or Task()
        dtype = dtype or jnp.result_type(float)
        return cls(
            jnp.asarray(task.start_deg, dtype),
            jnp.asarray(task.end_deg, dtype),
            jnp.asarray(task.t_final_s, dtype),
        )


def valid_inputs(B: Array, C: Array, move: Move) -> Array:
    """(...) bool, traceable: whether (B, C, move) lie in the domain where the energy is defined.

    B > 0, C >= 2 (else the acceleration is unbounded at t = 0), all finite, both end points
    inside the joint ranges, 0 < t_f < inf. Outside it the pure functions return NaN or
    meaningless numbers without raising (jit cannot raise on values): mask with this.
    """
    lo, hi = (jnp.asarray(v) for v in zip(*params.JOINT_RANGE_DEG, strict=True))

    def in_range(angles: Array) -> Array:
        return jnp.all(jnp.isfinite(angles) & (angles >= lo) & (angles <= hi), axis=-1)

    coefficients = jnp.all(jnp.isfinite(B) & (B > 0) & jnp.isfinite(C) & (C >= 2), axis=-1)
    t_f = jnp.asarray(move.t_final_s)
    return (
        coefficients
        & in_range(move.start_deg)
        & in_range(move.end_deg)
        & (jnp.isfinite(t_f) & (t_f > 0))
    )


def trapezoid(y: Array, dt: float) -> Array:
    """Trapezoidal rule on a uniform grid along axis -2 of (..., T, 7)."""
    return dt * (jnp.sum(y, axis=-2) - 0.5 * (y[..., 0, :] + y[..., -1, :]))


def default_time_block(backend: str = "rnea", n_samples: int = params.N_SAMPLES) -> int:
    """Time samples per iteration of `report`'s time loop: 64 for rnea on a GPU, else all
    ('rnea-pallas' runs its own loop, one sample at a time, inside the kernel).

    Measured (float32, 1e6 candidates, `benchmarks/time_loop.py`): on one H200 blocks of 16-64
    run 4.4x faster than one vectorized pass; on the 2-core CPU the vectorized pass is faster.
    """
    if backend == "rnea" and jax.default_backend() != "cpu":
        return min(64, n_samples)
    return n_samples


def default_chunk_size(backend: str = "rnea", gradient: bool = False, looped: bool = False) -> int:
    """Candidates per compiled chunk: bounded memory at any batch size.

    Measured on one H100 (float32, 1201 samples): MJX energy chunks of 1024 / 8192 peak at 2.3 / 18.7 GB
    for 3.7e4 / 4.2e4 trajectories/s and its reverse-mode gradient chunks of 8192 ran out of memory
    (63 GB asked, 1024 peak at 10.5 GB); rnea energy chunks of 4096 / 32768 peak at 1.0 / 7.5 GB; the
    Lagrangian route asked for 164 GB at 4096. rnea value+gradient (vectorized reverse pass, 1e5
    candidates, `benchmarks/time_loop.py --grad`): 4.1e5 / 3.5e5 trajectories/s at chunks of 8192 /
    32768; 131072 ran out of memory (86 GB asked). On the CPU small chunks cost nothing.
    """
    if jax.default_backend() == "cpu":
        return 32
    if backend == "rnea-pallas":  # 29 numbers in, 35 out per candidate: nothing else is stored
        return 1 << 20
    if looped and not gradient:
        return 131072  # the time loop keeps chunk x time_block points live, not chunk x T
    sizes = {"mjx": (4096, 1024), "rnea": (8192, 8192), "lagrange": (256, 64)}
    return sizes[backend][1 if gradient else 0]


def cpu_compiler_options(backend: str = "mjx") -> dict[str, str] | None:
    """XLA options that make the MJX backend fast on XLA:CPU (docs/numerics.md), or None where not needed.

    XLA:CPU's fusion pass makes MJX's small-matrix kinematics about 700x slower than without it
    (13 s vs 0.017 s per 1201-sample trajectory on 2 cores). The fused `rnea` backend is the opposite
    case: it is written for fusion and runs 2x faster with it, so it keeps XLA's defaults. The option
    is set per compiled function (not through XLA_FLAGS), so GPUs and the user's own code are untouched.
    """
    if backend == "mjx" and jax.default_backend() == "cpu":
        return {"xla_disable_hlo_passes": "fusion"}
    return None


def energy_report(
    B: Array,
    C: Array,
    move: Move | Task | None = None,
    *,
    torque: TorqueFn,
    n_samples: int = params.N_SAMPLES,
    energy_measure: str = "abs",
    time_block: int | None = None,
    precision: str = "highest",
    kernel: Callable | None = None,
) -> EnergyReport:
    """Energy, per-joint energy, peaks, arrival errors and flags of S-curves (pure, traceable).

    B, C: (..., 7); move: a :class:`Move` of arrays (traced: any leading shape, ``grad`` reaches
    the angles and t_f) or a :class:`Task` of numbers (constants: the grid is the exact host
    grid; default the study's move); torque: an inverse-dynamics function
    (:func:`~baxter_jax.physics.dynamics.torque_fn`); n_samples: uniform samples including both
    ends (static); time_block: samples per iteration of the time loop
    (:mod:`baxter_jax.physics.timeloop`), None for one vectorized pass; kernel: instead of the
    time loop, a fused kernel ``(B, C, start, end, t_f) -> (integral of the power over the unit
    grid, peak |tau|, peak |qd|)`` (:func:`~baxter_jax.physics.pallas_kernel.time_integrals`;
    ``torque`` and ``time_block`` are then unused). Returns arrays of the broadcast leading
    shape (...).
    """
    move = Task() if move is None else move
    B, C = jnp.asarray(B), jnp.asarray(C)
    dtype = jnp.result_type(B, C)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
        B, C = B.astype(dtype), C.astype(dtype)
    start = jnp.asarray(move.start_deg, dtype)
    end = jnp.asarray(move.end_deg, dtype)
    if isinstance(move, Task):  # constants: times in s on the exact host grid
        t_final, scale = move.t_final_s, None
        times = move.times()
    else:  # traced: a grid in units of t_f, scaled inside
        t_final = scale = jnp.asarray(move.t_final_s, dtype)
        times = np.linspace(0.0, 1.0, n_samples)
    if times.size != n_samples:
        raise ValueError(f"the Task has {times.size} samples, n_samples is {n_samples}")
    measure = jnp.abs if energy_measure == "abs" else lambda p: jnp.maximum(p, 0.0)

    def point(s: Array) -> tuple[Array, Array, Array]:
        t = s if scale is None else s * scale[..., None]
        q, qd, qdd = trajectory.joint_states(B, C, t, start, end)
        tau = torque(q, qd, qdd)
        return measure(tau * qd), tau, qd

    with jax.default_matmul_precision(precision):
        if kernel is not None:
            t_f = jnp.asarray(t_final, dtype)
            per_joint, peak_tau, peak_qd = kernel(B, C, start, end, t_f)
            scale = t_f  # the kernel integrates over s = t / t_f
        elif time_block is None or time_block >= n_samples:
            power, tau, qd = point(jnp.asarray(times, dtype))
            # a Python float: weakly typed, so a float32 report stays float32 under x64
            per_joint = trapezoid(power, float(times[-1] - times[0]) / (n_samples - 1))
            peak_tau = timeloop.peak_abs(tau)
            peak_qd = timeloop.peak_abs(qd)
        else:
            t_blocks, w_blocks = (jnp.asarray(a, dtype) for a in timeloop.blocks(times, time_block))
            lead = () if scale is None else scale.shape + (1,)
            batch = jnp.broadcast_shapes(B.shape, C.shape, start.shape, end.shape, lead)[:-1]
            per_joint, peak_tau, peak_qd = timeloop.reduce_over_time(
                point, t_blocks, w_blocks, batch, dtype
            )
        if scale is not None:
            per_joint = per_joint * scale[..., None]
    arrival = trajectory.arrival_error_deg(B, C, t_final, start, end)
    return EnergyReport(
        energy_J=jnp.sum(per_joint, axis=-1),
        energy_per_joint_J=per_joint,
        peak_abs_torque_Nm=peak_tau,
        peak_abs_velocity_rad_s=peak_qd,
        arrival_error_deg=arrival,
        torque_limit_ok=jnp.all(peak_tau <= jnp.asarray(params.TORQUE_LIMIT_NM, dtype), axis=-1),
        velocity_limit_ok=jnp.all(
            peak_qd <= jnp.asarray(params.VELOCITY_LIMIT_RAD_S, dtype), axis=-1
        ),
        arrival_ok=jnp.all(arrival <= params.ARRIVAL_TOLERANCE_DEG, axis=-1),
    )


def constraint_vector(report: EnergyReport) -> Array:
    """The strict constraints as g(x) <= 0, (..., 21): peak |tau| / limit - 1 (7 joints), peak
    |qd| / limit - 1 (7), arrival error / 0.5 deg - 1 (7), in that order (dimensionless)."""
    dt = report.energy_J.dtype
    return jnp.concatenate(
        [
            report.peak_abs_torque_Nm / jnp.asarray(params.TORQUE_LIMIT_NM, dt) - 1.0,
            report.peak_abs_velocity_rad_s / jnp.asarray(params.VELOCITY_LIMIT_RAD_S, dt) - 1.0,
            report.arrival_error_deg / params.ARRIVAL_TOLERANCE_DEG - 1.0,
        ],
        axis=-1,
    )


def constraint_violations(report: EnergyReport) -> dict[str, Array]:
    """Normalized violations (...,) of the strict constraints, each >= 0 and 0 iff satisfied."""
    g = jnp.maximum(constraint_vector(report), 0.0)
    j = params.N_JOINTS
    return {
        "torque": jnp.sum(g[..., :j], axis=-1),
        "velocity": jnp.sum(g[..., j : 2 * j], axis=-1),
        "arrival": jnp.sum(g[..., 2 * j :], axis=-1),
    }


def penalty(report: EnergyReport, weight_J: float = params.PENALTY_WEIGHT_J) -> Array:
    """Strict penalty ``w * sum_k (v_k + v_k**2)`` in J, (...); 0 on feasible points."""
    return weight_J * sum(v + v * v for v in constraint_violations(report).values())


def constrained_objective(
    report: EnergyReport, penalty_weight_J: float = params.PENALTY_WEIGHT_J
) -> Array:
    """The strict preset's objective (J), (...): energy plus :func:`penalty`; equals the energy
    wherever every constraint holds."""
    return report.energy_J + penalty(report, penalty_weight_J)


class Evaluator:
    """Energy and constraints of S-curve trajectories for one model, task and numerics setting.

    backend: 'rnea' (fused Newton-Euler on the MJCF model, the fast default), 'rnea-pallas' (the
    same model, the whole time loop of the report in one Pallas kernel with its own adjoint kernel,
    :mod:`baxter_jax.physics.pallas_kernel`; one device, reverse mode only; in Pallas' interpreter
    off the GPU), 'mjx' (MuJoCo MJX
    `qfrc_inverse`, the reference every backend is tested against) or 'lagrange'; dtype: 'float32' or 'float64' (needs jax_enable_x64);
    precision: matmul precision ('highest' by default: TF32 would make float32 wrong at 1e-2 on GPU);
    energy_measure: 'abs' (sum |tau qd|, the study's) or 'positive' (positive work only);
    chunk_size, grad_chunk_size: candidates per compiled chunk in `evaluate` and in `energy_and_grad`
    (None: `default_chunk_size` of the device); grad_mode: 'reverse' (jax.grad) or 'forward'
    (jax.jacfwd over the 14 coefficients: no stored residuals, more arithmetic);
    devices: the devices that share every chunk's candidates (default: all of ``jax.devices()``;
    with several, each chunk is split over a "batch" mesh, see :mod:`baxter_jax.util.sharding`);
    time_block: samples per iteration of the time loop of `report` (:mod:`baxter_jax.physics.timeloop`;
    None: `default_time_block`; >= n_samples: one vectorized pass over all samples);
    grad_time_block: the same for the differentiated report (`energy_and_grad`, the optimizers'
    gradients; None: all samples, the vectorized pass, which is the faster one to differentiate).
    """

    def __init__(
        self,
        task: Task | None = None,
        arm: ArmParams | None = None,
        *,
        backend: str = "rnea",
        dtype: str = "float32",
        precision: str = "highest",
        energy_measure: str = "abs",
        chunk_size: int | None = None,
        grad_chunk_size: int | None = None,
        grad_mode: str = "reverse",
        devices: Sequence[jax.Device] | None = None,
        time_block: int | None = None,
        grad_time_block: int | None = None,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
        if dtype not in DTYPES:
            raise ValueError(f"unknown dtype {dtype!r}; expected one of {tuple(DTYPES)}")
        if dtype == "float64" and not jax.config.jax_enable_x64:
            raise ValueError(
                "dtype='float64' needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
                "before any JAX work (the CLI's --x64 does this)"
            )
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
        if energy_measure not in ENERGY_MEASURES:
            raise ValueError(
                f"unknown energy measure {energy_measure!r}; expected one of {ENERGY_MEASURES}"
            )
        if grad_mode not in GRAD_MODES:
            raise ValueError(f"unknown grad_mode {grad_mode!r}; expected one of {GRAD_MODES}")
        if backend == "rnea-pallas" and grad_mode != "reverse":
            raise ValueError(
                "backend 'rnea-pallas' differentiates in reverse mode only (its gradient is a "
                f"custom_vjp kernel), got grad_mode={grad_mode!r}"
            )
        sizes = (("chunk_size", chunk_size), ("grad_chunk_size", grad_chunk_size))
        blocks = (("time_block", time_block), ("grad_time_block", grad_time_block))
        for name, value in (*sizes, *blocks):
            if value is not None and (int(value) != value or value < 1):
                raise ValueError(f"{name} must be a positive integer, got {value}")
        self.devices = tuple(jax.devices() if devices is None else devices)
        # The mesh of the devices in use; None keeps the plain single-device path.
        self.mesh = (
            sharding.batch_mesh(self.devices)
            if devices is not None or len(self.devices) > 1
            else None
        )
        if backend == "rnea-pallas" and self.mesh is not None:
            raise ValueError(
                f"backend 'rnea-pallas' runs on one device, got {len(self.devices)}: pass "
                "devices=[one device] or use backend 'rnea'"
            )
        self.task = task or Task()
        self.arm = arm or ArmParams()
        self.backend = backend
        self.dtype = dtype
        self.precision = precision
        self.energy_measure = energy_measure
        self.grad_mode = grad_mode
        n_t = self.task.n_samples
        self.time_block = min(int(time_block or default_time_block(backend, n_t)), n_t)
        self.grad_time_block = min(int(grad_time_block or n_t), n_t)
        looped = self.time_block < n_t
        self.chunk_size = int(chunk_size or default_chunk_size(backend, looped=looped))
        self.grad_chunk_size = int(grad_chunk_size or default_chunk_size(backend, gradient=True))
        self._jdtype = DTYPES[dtype]
        self._torque = torque_fn(backend, self.arm, self._jdtype)
        self._kernel = None
        if backend == "rnea-pallas":
            config = pallas_kernel.KernelConfig(
                rnea.chain_from_model(mj_model(self.arm)), n_t, energy_measure
            )
            self._kernel = functools.partial(pallas_kernel.time_integrals, config)
        self._t = jnp.asarray(self.task.times(), self._jdtype)
        self._start = jnp.asarray(self.task.start_deg, self._jdtype)
        self._end = jnp.asarray(self.task.end_deg, self._jdtype)
        self._jit_cache: dict[str, Callable] = {}

    def __repr__(self) -> str:
        return (
            f"Evaluator(backend={self.backend!r}, dtype={self.dtype!r}, t_f={self.task.t_final_s} s, "
            f"n_samples={self.task.n_samples}, spring_stiffness={self.arm.spring_stiffness} N/m)"
        )

    def settings(self) -> dict[str, object]:
        """The settings that determine the numbers (recorded next to every result)."""
        return {
            "backend": self.backend,
            "dtype": self.dtype,
            "t_final_s": self.task.t_final_s,
            "n_samples": self.task.n_samples,
            "spring_stiffness_N_m": self.arm.spring_stiffness,
            "energy_measure": self.energy_measure,
            "device_count": len(self.devices),
            "time_block": self.time_block,
            "grad_time_block": self.grad_time_block,
        }

    # ---- pure JAX functions ------------------------------------------------------------------

    def _cast(self, B: Array, C: Array) -> tuple[Array, Array]:
        B, C = jnp.asarray(B, self._jdtype), jnp.asarray(C, self._jdtype)
        if B.shape[-1:] != (params.N_JOINTS,) or C.shape[-1:] != (params.N_JOINTS,):
            raise ValueError(f"B and C need a last axis of 7, got shapes {B.shape} and {C.shape}")
        return B, C

    def move(self) -> Move:
        """The evaluator's task as a :class:`Move` of arrays of its dtype."""
        return Move.of(self.task, self._jdtype)

    def joint_states(
        self, B: Array, C: Array, move: Move | None = None
    ) -> tuple[Array, Array, Array]:
        """q (rad), qd (rad/s), qdd (rad/s^2) on the time grid, each (..., T, 7).

        ``move``: a traced :class:`Move` (default: the evaluator's task, as constants).
        """
        B, C = self._cast(B, C)
        if move is None:
            return trajectory.joint_states(B, C, self._t, self._start, self._end)
        s = jnp.asarray(np.linspace(0.0, 1.0, self.task.n_samples), self._jdtype)
        t = s * jnp.asarray(move.t_final_s, self._jdtype)[..., None]
        return trajectory.joint_states(B, C, t, move.start_deg, move.end_deg)

    def torques(self, B: Array, C: Array, move: Move | None = None) -> Array:
        """Inverse-dynamics joint torques (N m) on the time grid, (..., T, 7)."""
        with jax.default_matmul_precision(self.precision):
            return self._torque(*self.joint_states(B, C, move))

    def report(
        self, B: Array, C: Array, move: Move | None = None, *, gradient: bool = False
    ) -> EnergyReport:
        """:func:`energy_report` with this evaluator's model and numerics (pure, any shape).

        ``move``: a traced :class:`Move` (default: the evaluator's task). ``gradient=True``: the
        time blocking chosen for differentiation (``grad_time_block``); the numbers are the same
        either way (to rounding).
        """
        B, C = self._cast(B, C)
        block = self.grad_time_block if gradient else self.time_block
        return energy_report(
            B,
            C,
            self.task if move is None else move,
            torque=self._torque,
            n_samples=self.task.n_samples,
            energy_measure=self.energy_measure,
            time_block=None if block >= self.task.n_samples else block,
            precision=self.precision,
            kernel=self._kernel,
        )

    def energy(
        self, B: Array, C: Array, move: Move | None = None, *, gradient: bool = False
    ) -> Array:
        """Total energy (J), (...); ``move`` and ``gradient``: as in :meth:`report`."""
        return self.report(B, C, move, gradient=gradient).energy_J

    def objective(
        self,
        B: Array,
        C: Array,
        move: Move | None = None,
        *,
        penalty_weight_J: float = params.PENALTY_WEIGHT_J,
        gradient: bool = False,
    ) -> Array:
        """The constrained objective (J), (...): energy plus the strict penalty (pure); see
        :func:`constrained_objective`. For constraints handled by the caller, use
        ``constraint_vector(ev.report(B, C, move))`` (g <= 0 where feasible)."""
        report = self.report(B, C, move, gradient=gradient)
        return constrained_objective(report, penalty_weight_J)

    def jit(self, fun: Callable, **jit_kwargs: Any) -> Callable:
        """``jax.jit(fun)`` with this backend's compiler options (:func:`cpu_compiler_options`).

        XLA options can only be given to a top-level ``jax.jit``: a function of your own that
        calls this evaluator (MJX on the CPU needs its fusion pass off) is jitted with this,
        not inside another jit. The default ``rnea`` backend needs no options.
        """
        return jax.jit(fun, compiler_options=cpu_compiler_options(self.backend), **jit_kwargs)

    # ---- host-side batch entry points --------------------------------------------------------

    def evaluate(self, B, C) -> EnergyReport:
        """`report` for any number of candidates, in memory-bounded jitted chunks; numpy out."""
        B, C, batch_shape = self._validated(B, C)
        out = self._chunked("report", lambda b, c: self.report(b, c), B, C, self.chunk_size)
        return EnergyReport(*(x.reshape(batch_shape + x.shape[1:]) for x in out))

    def energy_and_grad(self, B, C) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Energy (J) and its exact gradients dE/dB, dE/dC (reverse mode), chunk by chunk.

        Each chunk's gradient is complete before the next starts, so memory is bounded.
        Returns energy (...), dE/dB (..., 7), dE/dC (..., 7).
        """
        B, C, batch_shape = self._validated(B, C)
        if self.grad_mode == "reverse":
            single = jax.value_and_grad(
                lambda b, c: self.energy(b, c, gradient=True), argnums=(0, 1)
            )
        else:
            jac = jax.jacfwd(
                lambda b, c: (self.energy(b, c, gradient=True),) * 2, argnums=(0, 1), has_aux=True
            )

            def single(b, c):
                grads, value = jac(b, c)
                return value, grads

        def chunk(b, c):
            e, (gb, gc) = jax.vmap(single)(b, c)
            return e, gb, gc

        out = self._chunked("energy_and_grad", chunk, B, C, self.grad_chunk_size)
        return tuple(x.reshape(batch_shape + x.shape[1:]) for x in out)

    def trajectory(self, B, C) -> dict[str, np.ndarray]:
        """Time grid and q, qd, qdd, tau of candidates (..., 7) as numpy: t (T,), others (..., T, 7)."""
        B, C, batch_shape = self._validated(B, C)
        if "trajectory" not in self._jit_cache:
            fn = lambda b, c: (*self.joint_states(b, c), self.torques(b, c))
            self._jit_cache["trajectory"] = jax.jit(
                fn, compiler_options=cpu_compiler_options(self.backend)
            )
        with jax.default_matmul_precision(self.precision):
            out = self._jit_cache["trajectory"](
                jnp.asarray(B, self._jdtype), jnp.asarray(C, self._jdtype)
            )
        names = ("q_rad", "qd_rad_s", "qdd_rad_s2", "tau_Nm")
        shaped = {k: np.asarray(v).reshape(batch_shape + v.shape[1:]) for k, v in zip(names, out)}
        return {"t_s": self.task.times(), **shaped}

    def _validated(self, B, C) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
        B, C = validate_coefficients(B, C)
        return B.reshape(-1, params.N_JOINTS), C.reshape(-1, params.N_JOINTS), B.shape[:-1]

    def _chunked(self, name: str, fn: Callable, B: np.ndarray, C: np.ndarray, chunk_size: int):
        """Apply fn(b, c) (chunk, 7) -> tuple of (chunk, ...) arrays to all rows, chunk by chunk.

        One compiled function serves every chunk (the last one is padded by repeating its last row,
        which keeps every lane finite), so memory is bounded by the chunk size and a new batch size
        compiles nothing new once it exceeds the chunk size. On several devices a chunk's rows are a
        multiple of the device count and split over the mesh, so the jitted chunk runs partitioned.
        """
        n = B.shape[0]
        if n == 0:  # an empty batch: one valid row gives the outputs' shapes; none is returned
            B = C = np.full((1, B.shape[-1]), 2.0)
        size = sharding.chunk_rows(n, chunk_size, 1 if self.mesh is None else self.mesh.size)
        B, _ = sharding.pad_to_multiple(B, size)
        C, _ = sharding.pad_to_multiple(C, size)
        if name not in self._jit_cache:
            self._jit_cache[name] = jax.jit(fn, compiler_options=cpu_compiler_options(self.backend))
        compiled = self._jit_cache[name]
        with jax.default_matmul_precision(self.precision):
            parts = [
                compiled(self._put(B[i : i + size]), self._put(C[i : i + size]))
                for i in range(0, B.shape[0], size)
            ]
        return [
            np.concatenate([sharding.gather_batch(p[k]) for p in parts])[:n]
            for k in range(len(parts[0]))
        ]

    def _put(self, x: np.ndarray) -> Array:
        """Rows (chunk, 7) as the evaluator's dtype: split over the mesh, or on the default device."""
        if self.mesh is None:
            return jnp.asarray(x, self._jdtype)
        return sharding.shard_batch(np.asarray(x, self._jdtype), self.mesh)[0]


def validate_coefficients(B, C) -> tuple[np.ndarray, np.ndarray]:
    """Check coefficient arrays before a batch evaluation; returns float64 numpy (..., 7) arrays.

    Raises ValueError for a wrong shape, NaN/inf, B <= 0 or C < 2 (for C < 2 the acceleration
    B C (C-1) t^(C-2) is unbounded at t = 0). Coefficients outside the study's box of Eqs. 11-15 are
    allowed but flagged with a warning.
    """
    B = np.asarray(B, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    for name, x in (("B", B), ("C", C)):
        if x.ndim == 0 or x.shape[-1] != params.N_JOINTS:
            raise ValueError(f"{name} must have shape (..., 7), one value per joint; got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(
                f"{name} contains NaN or inf at indices {np.argwhere(~np.isfinite(x))[:5].tolist()}"
            )
    if B.shape != C.shape:
        raise ValueError(f"B and C must have the same shape, got {B.shape} and {C.shape}")
    if np.any(B <= 0):
        raise ValueError(
            f"B must be > 0 (the S-curve never leaves its start otherwise); min B = {B.min()}"
        )
    if np.any(C < 2):
        raise ValueError(
            f"C must be >= 2: the acceleration ~ t^(C-2) is unbounded at t = 0 otherwise; min C = {C.min()}"
        )
    violations = bounds_violations(B, C)
    if violations:
        warnings.warn(
            "coefficients outside the study's bounds (Eqs. 11-15): " + "; ".join(violations),
            stacklevel=3,
        )
    return B, C


def bounds_violations(B, C) -> list[str]:
    """Which coefficients lie outside the study's box of Eqs. 11-15, e.g. ['B of s0, w2']."""
    out = []
    boxes = (("B", B, params.B_MIN, params.B_MAX), ("C", C, params.C_MIN, params.C_MAX))
    for name, x, lo, hi in boxes:
        bad = (np.asarray(x) < np.array(lo)) | (np.asarray(x) > np.array(hi))
        if bad.any():
            joints = [params.JOINT_NAMES[j] for j in sorted(set(np.nonzero(bad)[-1]))]
            out.append(f"{name} of {', '.join(joints)}")
    return out
