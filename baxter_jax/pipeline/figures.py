"""The reproduction's figures (matplotlib, Agg backend).

Figure analogues of the study: joint angles and velocities (Figs. 5-6, `plot_trajectories`),
torques with their limits (Fig. 3, `plot_torques`), instantaneous power (Fig. 13, `plot_power`),
optimizer convergence (Figs. 4, 9, 15, `plot_convergence`) and energy comparisons
(`plot_energy_bars`). Every plot is saved at 120 dpi, so a PNG is figsize x 120 pixels.
(The trajectory export is `baxter_jax.studies.export.export_trajectory`.)
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from baxter_jax import params
from baxter_jax.energy import Evaluator, trapezoid, validate_coefficients
from baxter_jax.studies.export import JOINT_LABELS
from baxter_jax.util.io import write_figure_atomic

__all__ = [
    "CONVERGENCE_COLUMNS",
    "DPI",
    "plot_convergence",
    "plot_energy_bars",
    "plot_power",
    "plot_torques",
    "plot_trajectories",
]

DPI = 120
# The history.csv columns (baxter_jax.studies.optimization) that plot_convergence reads.
CONVERGENCE_COLUMNS = ("best_energy_J", "evaluations", "gradient_evaluations", "wall_s")

Figsize = tuple[float, float]


# ---- trajectory plots --------------------------------------------------------------------------


def _stack_sets(sets: Mapping[str, tuple[Any, Any]]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Labels and the stacked (n, 7) B and C of named coefficient sets, validated."""
    if not isinstance(sets, Mapping) or not sets:
        raise ValueError(
            f"sets must be a non-empty dict {{label: (B, C)}} of coefficient sets, got {sets!r}"
        )
    Bs, Cs = [], []
    for name, pair in sets.items():
        if not (isinstance(pair, tuple | list) and len(pair) == 2):
            raise ValueError(f"set {name!r} must be a pair (B, C) of 7 values each, got {pair!r}")
        try:
            B, C = validate_coefficients(*pair)
        except ValueError as err:
            raise ValueError(f"set {name!r}: {err}") from None
        if B.shape != (params.N_JOINTS,):
            raise ValueError(f"set {name!r}: B and C must have shape (7,), got {B.shape}")
        Bs.append(B)
        Cs.append(C)
    return [str(k) for k in sets], np.stack(Bs), np.stack(Cs)


def _batch_trajectory(
    evaluator: Evaluator, sets: Mapping[str, tuple[Any, Any]]
) -> tuple[list[str], dict[str, np.ndarray]]:
    """Labels and ``evaluator.trajectory`` of all sets in one batched call (arrays (n, T, 7))."""
    labels, B, C = _stack_sets(sets)
    return labels, evaluator.trajectory(B, C)


def _energy_per_joint_J(evaluator: Evaluator, traj: dict[str, np.ndarray]) -> np.ndarray:
    """Per-joint energy (J, (..., 7)) of ``evaluator.trajectory`` output, as its ``report`` does.

    The evaluator's energy measure and trapezoidal rule on its grid, applied to samples already
    computed: an ``evaluate`` of the same batch would compile one more function (seconds on a CPU).
    """
    power = traj["tau_Nm"] * traj["qd_rad_s"]
    if evaluator.energy_measure == "abs":
        measured = np.abs(power)
    elif evaluator.energy_measure == "positive":
        measured = np.maximum(power, 0.0)
    else:
        raise ValueError(f"no per-joint energy for the measure {evaluator.energy_measure!r}")
    dt = evaluator.task.t_final_s / (evaluator.task.n_samples - 1)
    return np.asarray(trapezoid(measured, dt))


def _save(fig: plt.Figure, path: str | os.PathLike[str]) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_figure_atomic(fig, out, dpi=DPI)
    plt.close(fig)
    return out


def _joint_grid(figsize: Figsize) -> tuple[plt.Figure, list[plt.Axes], plt.Axes]:
    """A 4 x 2 grid: seven joint panels (shared time axis) and an eighth one for the legend."""
    fig, axes = plt.subplots(4, 2, figsize=figsize, sharex=True, layout="constrained")
    flat = list(axes.ravel())
    legend_ax = flat[-1]
    legend_ax.axis("off")
    for ax in flat[-3:-1]:
        ax.xaxis.set_tick_params(labelbottom=True)
        ax.set_xlabel("time (s)")
    return fig, flat[:-1], legend_ax


def plot_trajectories(
    evaluator: Evaluator,
    sets: Mapping[str, tuple[Any, Any]],
    path: str | os.PathLike[str],
    *,
    figsize: Figsize = (10.0, 14.0),
    title: str = "",
) -> Path:
    """Figs. 5-6 analogue: angle q (deg) and velocity qd (deg/s) of every joint vs time (s).

    sets: {label: (B, C)}, each (7,); one line per set. A 7 x 2 grid (row: joint; columns: q,
    qd) with the task's start and end angles drawn as horizontal lines. Returns the written path.
    """
    labels, traj = _batch_trajectory(evaluator, sets)
    t = traj["t_s"]
    q_deg, qd_deg = np.degrees(traj["q_rad"]), np.degrees(traj["qd_rad_s"])
    task = evaluator.task
    fig, axes = plt.subplots(params.N_JOINTS, 2, figsize=figsize, sharex=True, layout="constrained")
    for j, joint in enumerate(JOINT_LABELS):
        ax_q, ax_qd = axes[j]
        ax_q.axhline(task.start_deg[j], color="0.55", ls=":", lw=1.0, label="start angle")
        ax_q.axhline(task.end_deg[j], color="0.3", ls="--", lw=1.0, label="end angle")
        for i, name in enumerate(labels):
            ax_q.plot(t, q_deg[i, :, j], color=f"C{i}", lw=1.4, label=name)
            ax_qd.plot(t, qd_deg[i, :, j], color=f"C{i}", lw=1.4)
        ax_q.set_ylabel(f"{joint} q (deg)")
        ax_qd.set_ylabel(f"{joint} q̇ (deg/s)")
        for ax in (ax_q, ax_qd):
            ax.grid(alpha=0.3)
    axes[0, 0].set_title("joint angle")
    axes[0, 1].set_title("joint velocity")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside upper center", ncols=min(len(names), 4))
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_torques(
    evaluator: Evaluator,
    sets: Mapping[str, tuple[Any, Any]],
    path: str | os.PathLike[str],
    *,
    limit_view_fraction: float = 0.5,
    figsize: Figsize = (10.0, 10.0),
    title: str = "",
) -> Path:
    """Fig. 3 analogue: inverse-dynamics torque (N m) of every joint vs time (s), with ±tau_max.

    sets: {label: (B, C)}, each (7,); one line per set, seven panels, the manufacturer's torque
    limits of ``params.TORQUE_LIMIT_NM`` as dashed lines and each panel's peak |tau| as a
    fraction of its limit in the panel title. A panel whose peak is below ``limit_view_fraction``
    of its limit is scaled to its data (the wrist torques are ~1 % of theirs and would be flat
    lines otherwise); 0 keeps the limits in view everywhere. Returns the written path.
    """
    if not 0.0 <= limit_view_fraction <= 1.0:
        raise ValueError(f"limit_view_fraction must be in [0, 1], got {limit_view_fraction}")
    labels, traj = _batch_trajectory(evaluator, sets)
    t, tau = traj["t_s"], traj["tau_Nm"]
    fig, axes, legend_ax = _joint_grid(figsize)
    for j, (ax, joint) in enumerate(zip(axes, JOINT_LABELS, strict=True)):
        limit = params.TORQUE_LIMIT_NM[j]
        for i, name in enumerate(labels):
            ax.plot(t, tau[i, :, j], color=f"C{i}", lw=1.4, label=name)
        ax.axhline(
            limit,
            color="C3",
            ls="--",
            lw=1.0,
            label=f"±τ_max (in view where the peak is ≥ {100 * limit_view_fraction:.0f} % of it)",
        )
        ax.axhline(-limit, color="C3", ls="--", lw=1.0)
        peak = float(np.max(np.abs(tau[:, :, j])))
        if peak < limit_view_fraction * limit:
            lo, hi = float(tau[:, :, j].min()), float(tau[:, :, j].max())
            pad = 0.08 * max(hi - lo, 1e-3 * limit)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_title(
            f"peak |τ| {peak:.3g} N m = {100 * peak / limit:.2g} % of τ_max = {limit:g} N m",
            fontsize="small",
        )
        ax.set_ylabel(f"{joint} τ (N m)")
        ax.grid(alpha=0.3)
    handles, names = axes[0].get_legend_handles_labels()
    legend_ax.legend(handles, names, loc="center", frameon=False)
    fig.suptitle(title or "Joint torques")
    return _save(fig, path)


def plot_power(
    evaluator: Evaluator,
    sets: Mapping[str, tuple[Any, Any]],
    path: str | os.PathLike[str],
    *,
    figsize: Figsize = (10.0, 10.0),
    title: str = "",
) -> Path:
    """Fig. 13 analogue: instantaneous power tau_i qd_i (W) of every joint vs time (s).

    sets: {label: (B, C)}, each (7,); one line per set, seven panels. A legend row above each
    panel gives every set's energy of that joint (J: the evaluator's energy measure and quadrature, the numbers
    of its ``evaluate``); the eighth panel lists the totals. Returns the written path.
    """
    labels, traj = _batch_trajectory(evaluator, sets)
    t = traj["t_s"]
    power = traj["tau_Nm"] * traj["qd_rad_s"]
    per_joint = _energy_per_joint_J(evaluator, traj)
    total = per_joint.sum(axis=-1)
    n_cols = len(labels) if len(labels) <= 4 else -(-len(labels) // 2)
    fig, axes, legend_ax = _joint_grid(figsize)
    for j, (ax, joint) in enumerate(zip(axes, JOINT_LABELS, strict=True)):
        for i in range(len(labels)):
            ax.plot(t, power[i, :, j], color=f"C{i}", lw=1.4, label=f"{per_joint[i, j]:.3f} J")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(f"{joint} τq̇ (W)")
        ax.grid(alpha=0.3)
        ax.legend(  # a row above the panel: never on top of the curves
            loc="lower left",
            bbox_to_anchor=(0.0, 1.0),
            ncols=n_cols,
            fontsize="small",
            frameon=False,
            handlelength=1.2,
            columnspacing=1.0,
            borderaxespad=0.2,
        )
    handles = axes[0].get_lines()[: len(labels)]
    legend_ax.legend(
        handles,
        [f"{name}: {e:.3f} J" for name, e in zip(labels, total, strict=True)],
        loc="center",
        frameon=False,
        title=f"total energy ({evaluator.energy_measure} measure)",
    )
    fig.suptitle(title or "Instantaneous joint power")
    return _save(fig, path)


# ---- optimizer and energy summaries ------------------------------------------------------------


def _read_history(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The CONVERGENCE_COLUMNS of a history.csv as float arrays; ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"history file {path} does not exist (expected a run's history.csv)")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in CONVERGENCE_COLUMNS if c not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(
                f"history file {path} lacks the column(s) {missing}; it has "
                f"{reader.fieldnames}, expected {list(CONVERGENCE_COLUMNS)}"
            )
        rows = list(reader)
    if not rows:
        raise ValueError(f"history file {path} has no rows")
    try:
        return {c: np.array([float(r[c]) for r in rows]) for c in CONVERGENCE_COLUMNS}
    except (TypeError, ValueError) as err:
        raise ValueError(f"history file {path} has a non-numeric value: {err}") from None


def plot_convergence(
    histories: Mapping[str, str | os.PathLike[str]],
    path: str | os.PathLike[str],
    *,
    reference_lines: Mapping[str, float] | None = None,
    figsize: Figsize = (11.0, 4.2),
    title: str = "",
) -> Path:
    """Figs. 4, 9, 15 analogue: best objective (J) vs evaluations and vs wall time (s).

    histories: {label: path of a history.csv written by ``baxter_jax.studies.optimization.optimize``}; one
    line per run. Evaluations count a gradient as one (the runner's budget). reference_lines:
    {label: energy in J} drawn as horizontal lines (e.g. nominal, the study's GA optimum).
    Under the strict preset the objective is the penalized energy. With reference lines the
    y range ends a little above the highest of them, so that a penalized start (hundreds of J)
    does not flatten the curves; values above it leave the top of the plot. Returns the path.
    """
    if not isinstance(histories, Mapping) or not histories:
        raise ValueError(
            f"histories must be a non-empty dict {{label: history.csv path}}, got {histories!r}"
        )
    runs = {str(name): _read_history(p) for name, p in histories.items()}
    refs = {str(k): float(v) for k, v in (reference_lines or {}).items()}
    bad = {k: v for k, v in refs.items() if not math.isfinite(v)}
    if bad:
        raise ValueError(f"reference_lines must be finite energies in J, got {bad}")
    fig, (ax_n, ax_w) = plt.subplots(1, 2, figsize=figsize, sharey=True, layout="constrained")
    styles = ("--", ":", "-.", (0, (5, 2, 1, 2)))
    for ax, x_key, xlabel in (
        (ax_n, "evaluations", "evaluations (a gradient counts as one)"),
        (ax_w, "wall_s", "wall time (s)"),
    ):
        for i, (name, h) in enumerate(runs.items()):
            x = h["evaluations"] + h["gradient_evaluations"] if x_key == "evaluations" else h[x_key]
            ax.step(x, h["best_energy_J"], where="post", color=f"C{i}", lw=1.5, label=name)
        for k, (name, energy) in enumerate(refs.items()):
            ax.axhline(
                energy,
                color="0.35",
                ls=styles[k % len(styles)],
                lw=1.0,
                label=f"{name} ({energy:.3f} J)",
            )
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    finals = [
        float(np.nanmin(np.where(np.isfinite(h["best_energy_J"]), h["best_energy_J"], np.nan)))
        for h in runs.values()
        if np.any(np.isfinite(h["best_energy_J"]))
    ]
    if refs and finals:
        lo, hi = min(min(finals), *refs.values()), max(refs.values())
        pad = 0.08 * (hi - lo) if hi > lo else 0.01 * abs(hi) + 1e-9
        ax_n.set_ylim(lo - pad, hi + 2 * pad)
    ax_n.set_ylabel("best objective (J)")
    ax_n.ticklabel_format(axis="y", useOffset=False)
    handles, names = ax_n.get_legend_handles_labels()
    fig.legend(handles, names, loc="outside right center", fontsize="small")
    fig.suptitle(title or "Convergence")
    return _save(fig, path)


def plot_energy_bars(
    values: Mapping[str, float],
    path: str | os.PathLike[str],
    *,
    title: str = "",
    figsize: Figsize | None = None,
) -> Path:
    """Horizontal bars of energies (J) by label, top to bottom in the given order, values printed.

    values: {label: energy in J}, finite; figsize defaults to 7 in wide and 0.45 in per bar
    (at least 2.5 in). Returns the written path.
    """
    if not isinstance(values, Mapping) or not values:
        raise ValueError(f"values must be a non-empty dict {{label: energy in J}}, got {values!r}")
    try:
        energies = np.array([float(v) for v in values.values()])
    except (TypeError, ValueError) as err:
        raise ValueError(f"values must be numbers (energies in J): {err}") from None
    if not np.all(np.isfinite(energies)):
        bad = [k for k, v in zip(values, energies, strict=True) if not math.isfinite(v)]
        raise ValueError(f"values must be finite energies in J; not finite: {bad}")
    labels = [str(k) for k in values]
    n = len(labels)
    fig, ax = plt.subplots(figsize=figsize or (7.0, max(2.5, 0.45 * n + 1.2)), layout="constrained")
    pos = np.arange(n)
    ax.barh(pos, energies, color=[f"C{i % 10}" for i in range(n)], height=0.65)
    ax.bar_label(ax.containers[0], labels=[f"{e:.3f} J" for e in energies], padding=3)
    ax.set_yticks(pos, labels)
    ax.invert_yaxis()
    lo, hi = min(0.0, energies.min()), max(0.0, energies.max())
    span = (hi - lo) or 1.0
    ax.set_xlim(lo - (0.2 * span if lo < 0 else 0.0), hi + 0.2 * span)
    ax.axvline(0.0, color="k", lw=0.6)
    ax.set_xlabel("energy (J)")
    ax.grid(axis="x", alpha=0.3)
    if title:
        ax.set_title(title)
    return _save(fig, path)
