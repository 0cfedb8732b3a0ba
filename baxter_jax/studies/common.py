"""What every study shares: the cached evaluator of a setting and the record of one evaluation.

:func:`evaluate_record` is the one owner of the `baxter-jax evaluate --json` fields, and
:func:`feasible` the one owner of the strict feasibility rule of such a record.
"""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from baxter_jax import params
from baxter_jax.energy import EnergyReport, Evaluator, Task, bounds_violations
from baxter_jax.util.batching import pad_to_multiple

__all__ = ["REFERENCE_SETS", "evaluate_record", "evaluate_rows", "evaluator_for", "feasible"]

# The study's coefficient sets every optimum is compared with (params.COEFFICIENT_SETS).
REFERENCE_SETS = ("nominal", "paper-ga", "paper-gs")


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
    """``evaluator.evaluate`` of (n, 7) rows, padded to whole chunks so one compile serves all n."""
    n = B.shape[0]
    B, _ = pad_to_multiple(np.asarray(B), evaluator.chunk_size)
    C, _ = pad_to_multiple(np.asarray(C), evaluator.chunk_size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # out-of-box points are reported in bounds_violations
        report = evaluator.evaluate(B, C)
    return type(report)(*(np.asarray(f)[:n] for f in report))


def evaluate_record(
    evaluator: Evaluator, B, C, name: str = "optimized", report: EnergyReport | None = None
) -> dict[str, Any]:
    """The `baxter-jax evaluate --json` fields of one coefficient set (B, C each (7,))."""
    B, C = np.asarray(B, np.float64), np.asarray(C, np.float64)
    if report is None:
        report = evaluate_rows(evaluator, B[None], C[None])
        report = type(report)(*(f[0] for f in report))
    violations = bounds_violations(B, C)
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
        "within_paper_bounds": not violations,
        "bounds_violations": violations,
        "settings": evaluator.settings(),
    }


def feasible(record: dict[str, Any]) -> bool:
    """Whether an evaluation record meets every strict constraint (torque, velocity, arrival)."""
    return bool(record["torque_limit_ok"] and record["velocity_limit_ok"] and record["arrival_ok"])
