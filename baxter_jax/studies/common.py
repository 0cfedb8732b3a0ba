"""What every study shares: the cached evaluator of a setting and the record of one evaluation.

:func:`evaluate_record` is the one owner of the `baxter-jax evaluate --json` fields, and
:func:`feasible` the one owner of the strict feasibility rule of such a record.
"""

from __future__ import annotations

import functools
import inspect
import os
import warnings
import weakref
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import params
from baxter_jax.energy import (
    EnergyReport,
    Evaluator,
    Task,
    bounds_violations,
    default_chunk_size,
    default_time_block,
)
from baxter_jax.util.batching import bucket_rows, pad_to_multiple

__all__ = [
    "MAX_ANGLE_STEP_DEG",
    "REFERENCE_SETS",
    "check_memory",
    "check_time_grid",
    "evaluate_record",
    "evaluate_rows",
    "evaluator_for",
    "feasible",
    "largest_angle_step_deg",
]

# The study's coefficient sets every optimum is compared with (params.COEFFICIENT_SETS).
REFERENCE_SETS = ("nominal", "paper-ga", "paper-gs")
# A time grid resolves a move when no joint angle changes by more than this between consecutive
# samples. Measured in float64 against 4801 samples (docs/cost-and-constraints.md): the nominal
# at 41 samples takes steps of 11.3 deg with its energy within 7e-5 and its peaks within 0.4 %;
# the Table 5 optimum at 41 samples (15.5 deg steps) has its peak velocity 3 % low, at 61
# (10.3 deg) within 0.1 %; at 2 or 3 samples (60-120 deg steps) the energy is 0 or 12 J, not 29.8 J.
MAX_ANGLE_STEP_DEG = 12.0


def evaluator_for(
    backend: str | None = None,
    dtype: str | None = None,
    t_final_s: float = params.T_FINAL_S,
    n_samples: int = params.N_SAMPLES,
    spring_stiffness: float = params.SPRING_STIFFNESS_N_M,
    energy_measure: str = "abs",
    start_deg: Sequence[float] = params.START_DEG,
    end_deg: Sequence[float] = params.END_DEG,
) -> Evaluator:
    """A cached :class:`Evaluator` (so repeated runs reuse its compiled functions and problems).

    ``backend=None``: the Evaluator's default; ``dtype=None``: float64 if ``jax_enable_x64`` is
    on, else float32. Angles in degrees (7 each), t_f in s, stiffness in N/m.
    """
    if backend is None:
        backend = inspect.signature(Evaluator).parameters["backend"].default
    if dtype is None:
        dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    task = Task(tuple(start_deg), tuple(end_deg), float(t_final_s), int(n_samples))
    return _evaluator(backend, dtype, task, float(spring_stiffness), energy_measure)


@functools.cache
def _evaluator(
    backend: str, dtype: str, task: Task, spring_stiffness: float, energy_measure: str
) -> Evaluator:
    return Evaluator(
        task,
        params.ArmParams().replace(spring_stiffness=spring_stiffness),
        backend=backend,
        dtype=dtype,
        energy_measure=energy_measure,
    )


def evaluate_rows(evaluator: Evaluator, B: np.ndarray, C: np.ndarray) -> EnergyReport:
    """``evaluator.evaluate`` of (n, 7) rows, padded to a few sizes (:func:`bucket_rows`) so that
    few compilations serve every n and a handful of rows does not cost a GPU-sized chunk."""
    n = B.shape[0]
    rows = bucket_rows(n, evaluator.chunk_size)
    B, _ = pad_to_multiple(np.asarray(B), rows)
    C, _ = pad_to_multiple(np.asarray(C), rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # out-of-box points are reported in bounds_violations
        report = evaluator.evaluate(B, C)
    return type(report)(*(np.asarray(f)[:n] for f in report))


_ANGLE_STEPS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def largest_angle_step_deg(evaluator: Evaluator, B, C) -> np.ndarray:
    """The largest change of any joint angle between consecutive samples (deg), (...,).

    One jitted program per evaluator (and shape): run op by op, the trajectory's two dozen
    elementwise operations would each compile a program of their own in every process (a
    warm run recompiled them every time: they are below the persistent cache's threshold)."""
    if evaluator not in _ANGLE_STEPS:
        owner = weakref.ref(evaluator)  # the cached program must not keep its evaluator alive

        def steps(B: jax.Array, C: jax.Array) -> jax.Array:
            q = owner().joint_states(B, C)[0]
            return jnp.max(jnp.abs(jnp.diff(q, axis=-2)), axis=(-2, -1))

        _ANGLE_STEPS[evaluator] = jax.jit(steps)
    return np.degrees(np.asarray(_ANGLE_STEPS[evaluator](np.asarray(B), np.asarray(C))))


# Device memory per live (candidate, time sample) point, measured on one H100 at the default
# chunk sizes (energy.default_chunk_size): MJX energy 9.4 GB for 4096 x 1201 points (1.9 kB), its
# reverse-mode gradient 10.47 GB for 1024 x 1201 (8.5 kB); rnea's vectorized reverse-mode gradient 8.8 GB for
# 8192 x 1201 points (0.9 kB), its time-loop energy 2.1 GB for 131072 x 64 (0.26 kB); the
# rnea-pallas kernels keep a candidate per lane and nothing per sample (1 byte is generous). The
# other backends are held to MJX's numbers, the most any backend was seen to need.
BYTES_PER_POINT = {
    "mjx": {"energy": 2_000, "gradient": 8_600},
    "rnea": {"energy": 2_000, "gradient": 1_000},
    "rnea-pallas": {"energy": 1, "gradient": 1},
}


def estimated_memory_bytes(backend: str, n_samples: int, gradient: bool = False) -> int:
    """Upper estimate of the device memory (bytes) one chunk of an Evaluator of these settings
    needs (default chunk sizes and time blocks of the device; ``gradient``: value+gradient too)."""
    per_point = BYTES_PER_POINT.get(backend, BYTES_PER_POINT["mjx"])
    block = min(default_time_block(backend, n_samples), n_samples)
    looped = block < n_samples
    chunk = default_chunk_size(backend, looped=looped)
    need = chunk * block * per_point["energy"]
    if gradient:
        grad = default_chunk_size(backend, gradient=True) * n_samples
        need = max(need, grad * per_point["gradient"])
    return int(need)


def device_memory_bytes() -> int:
    """Memory of the default device: a GPU's limit, or the host's physical memory on the CPU."""
    device = jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(backend: str, n_samples: int, gradient: bool = False) -> None:
    """Refuse a sample count whose chunks cannot fit in the device's memory, before any work.

    :func:`estimated_memory_bytes` against :func:`device_memory_bytes`; ``ValueError`` with the
    numbers. Call it before building the Evaluator (its time grid alone is n_samples floats).
    """
    need, have = estimated_memory_bytes(backend, n_samples, gradient), device_memory_bytes()
    if need > have:
        raise ValueError(
            f"{n_samples} samples need about {need / 1e9:.3g} GB of device memory per chunk of "
            f"candidates, more than the {have / 1e9:.3g} GB there are; use fewer samples"
        )


def check_time_grid(evaluator: Evaluator) -> None:
    """Refuse a time grid that does not resolve the nominal move (see :data:`MAX_ANGLE_STEP_DEG`).

    Raises ``ValueError`` with the numbers (samples, t_f, the largest step) before any work.
    """
    task = evaluator.task
    B, C = (np.asarray(v, np.float64) for v in params.COEFFICIENT_SETS["nominal"])
    step = float(largest_angle_step_deg(evaluator, B, C))
    if not step <= MAX_ANGLE_STEP_DEG:
        raise ValueError(
            f"the time grid does not resolve the move: {task.n_samples} samples over "
            f"t_f = {task.t_final_s:g} s move a joint of the nominal trajectory by {step:.1f} deg "
            f"between consecutive samples (at most {MAX_ANGLE_STEP_DEG:g} deg resolves it); "
            "use more samples or a shorter t_f"
        )


def evaluate_record(
    evaluator: Evaluator, B, C, name: str = "optimized", report: EnergyReport | None = None
) -> dict[str, Any]:
    """The `baxter-jax evaluate --json` fields of one coefficient set (B, C each (7,))."""
    B, C = np.asarray(B, np.float64), np.asarray(C, np.float64)
    if report is None:
        report = evaluate_rows(evaluator, B[None], C[None])
        report = type(report)(*(f[0] for f in report))
    violations = bounds_violations(B, C)
    step = float(largest_angle_step_deg(evaluator, B, C))
    numbers = [report.energy_J, report.peak_abs_torque_Nm, report.peak_abs_velocity_rad_s]
    return {
        "coefficients": name,
        "B": B.tolist(),
        "C": C.tolist(),
        "energy_J": float(report.energy_J),
        "energy_per_joint_J": np.asarray(report.energy_per_joint_J).tolist(),
        "peak_abs_torque_Nm": np.asarray(report.peak_abs_torque_Nm).tolist(),
        "peak_abs_velocity_rad_s": np.asarray(report.peak_abs_velocity_rad_s).tolist(),
        "arrival_error_deg": np.asarray(report.arrival_error_deg).tolist(),
        "torque_limit_ok": bool(report.torque_limit_ok),
        "velocity_limit_ok": bool(report.velocity_limit_ok),
        "arrival_ok": bool(report.arrival_ok),
        "finite": bool(all(np.all(np.isfinite(np.asarray(x))) for x in numbers)),
        "largest_angle_step_deg": step,
        "time_grid_ok": bool(step <= MAX_ANGLE_STEP_DEG),
        "within_paper_bounds": not violations,
        "bounds_violations": violations,
        "settings": evaluator.settings(),
    }


def feasible(record: dict[str, Any]) -> bool:
    """Whether an evaluation record meets every strict constraint (torque, velocity, arrival).

    A non-finite result (NaN/inf energy or peaks) or a move the time grid does not resolve
    (its peaks are no maxima) is never feasible.
    """
    return bool(
        record["torque_limit_ok"]
        and record["velocity_limit_ok"]
        and record["arrival_ok"]
        and record.get("finite", True)
        and record.get("time_grid_ok", True)
    )
