"""Trajectories as files: one coefficient set as a JSON summary and a CSV at a fixed rate (100 Hz
by default), the form a position controller would be sent (columns t, q, qd, qdd, tau per joint)."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from baxter_jax import params
from baxter_jax.energy import Evaluator, Task, validate_coefficients
from baxter_jax.util.io import write_json_atomic, write_text_atomic

__all__ = ["JOINT_LABELS", "export_trajectory"]

JOINT_LABELS = tuple(name.upper() for name in params.JOINT_NAMES)  # the study's S0 ... W2
_RATE_TOLERANCE = 1e-9  # relative: t_f * rate_hz must be this close to an integer


def export_trajectory(
    evaluator: Evaluator,
    B,
    C,
    stem: str | os.PathLike[str],
    *,
    rate_hz: float = 100.0,
    label: str = "",
) -> dict[str, Any]:
    """Write one coefficient set as ``<stem>.json`` (summary) and ``<stem>.csv`` (samples).

    B, C: (7,). The CSV has the columns ``t_s``, ``q_<J>_rad``, ``qd_<J>_rad_s``,
    ``qdd_<J>_rad_s2`` and ``tau_<J>_Nm`` for the joints J = S0 ... W2, one row per sample at
    exactly ``rate_hz`` from t = 0 to t_f inclusive (t_f * rate_hz must be an integer); the
    samples come from an Evaluator with the same arm, backend, dtype and task on that grid. The
    JSON holds the label, B, C, the task, the rate, the CSV's name and columns, and the energy and
    per-joint report of ``evaluator`` (its own time grid, so the numbers match its ``evaluate``),
    with its settings.

    Returns the JSON dict.
    """
    B, C = validate_coefficients(B, C)
    if B.shape != (params.N_JOINTS,):
        raise ValueError(
            f"export_trajectory takes one coefficient set: B and C (7,), got {B.shape}"
        )
    rate = float(rate_hz)
    task = evaluator.task
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate_hz must be a positive number of samples per second, got {rate_hz}")
    intervals = task.t_final_s * rate
    n_intervals = round(intervals)
    if n_intervals < 1 or abs(intervals - n_intervals) > _RATE_TOLERANCE * max(1.0, intervals):
        raise ValueError(
            f"t_f * rate_hz = {task.t_final_s} s * {rate} Hz = {intervals} is not a positive "
            "integer: choose a rate that divides the move into whole sample periods"
        )
    n_samples = n_intervals + 1
    if task.n_samples == n_samples:
        sampler = evaluator
    else:
        sampler = Evaluator(
            Task(task.start_deg, task.end_deg, task.t_final_s, n_samples),
            evaluator.arm,
            backend=evaluator.backend,
            dtype=evaluator.dtype,
            precision=evaluator.precision,
            energy_measure=evaluator.energy_measure,
        )
    traj = sampler.trajectory(B, C)
    # k / rate is the correctly rounded sample time (linspace's k * step can be off by an ulp).
    t = np.arange(n_samples) / rate
    blocks = {
        "q": (traj["q_rad"], "rad"),
        "qd": (traj["qd_rad_s"], "rad_s"),
        "qdd": (traj["qdd_rad_s2"], "rad_s2"),
        "tau": (traj["tau_Nm"], "Nm"),
    }
    columns = ["t_s"] + [
        f"{name}_{joint}_{unit}" for name, (_, unit) in blocks.items() for joint in JOINT_LABELS
    ]
    table = np.column_stack([t] + [np.asarray(x, np.float64) for x, _ in blocks.values()])

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    csv_path = stem.with_name(stem.name + ".csv")
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(columns)
    writer.writerows(table.tolist())  # floats as repr: shortest exact round trip
    write_text_atomic(csv_path, buffer.getvalue())

    report = evaluator.evaluate(B[None], C[None])
    per_joint = {
        key: np.asarray(getattr(report, key))[0].tolist()
        for key in (
            "energy_per_joint_J",
            "peak_abs_torque_Nm",
            "peak_abs_velocity_rad_s",
            "arrival_error_deg",
        )
    }
    flags = {
        key: bool(np.asarray(getattr(report, key))[0])
        for key in ("torque_limit_ok", "velocity_limit_ok", "arrival_ok")
    }
    record = {
        "label": label,
        "B": B.tolist(),
        "C": C.tolist(),
        "task": {
            "start_deg": list(task.start_deg),
            "end_deg": list(task.end_deg),
            "t_final_s": task.t_final_s,
        },
        "rate_hz": rate,
        "n_samples": n_samples,
        "joint_names": list(JOINT_LABELS),
        "csv_file": csv_path.name,
        "csv_columns": columns,
        "energy_J": float(np.asarray(report.energy_J)[0]),
        **per_joint,
        **flags,
        "settings": evaluator.settings(),
    }
    write_json_atomic(stem.with_name(stem.name + ".json"), record)
    return record
