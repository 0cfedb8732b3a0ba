"""The finite-difference step-size study (the study's Figs. 11, 12, 14) and `baxter-jax stepsize`.

:func:`stepsize_study` runs the multistart local solver (:mod:`baxter_jax.optim.multistart`:
GlobalSearch-style screening, then projected-BFGS local searches) from the SAME trial and start
points (same seed) once per finite-difference step ``h`` with forward differences (fmincon's
convention ``delta_i = h * max(|z_i|, 1)`` on the scaled variables, docs/study.md) and once with exact
autodiff gradients, and reports per setting:

- iterations: total over the local searches, mean per lane, and the longest lane;
- objective evaluations: all of them (trial points + line-search trials + finite-difference
  points, ``d = 14`` per forward-difference gradient) and each part separately, plus the
  gradient count (an exact gradient is one reverse-mode pass, not counted in ``evaluations``);
- the best energy (re-evaluated on the host) and its relative change vs the exact-gradient run,
  and the largest change of the optimum in scaled coordinates (fraction of the box width);
- wall time (compilation excluded: each gradient mode is compiled by a warm-up before timing,
  and ``fd_step`` is a traced value, so every ``h`` shares one compiled solver).

The study is defined in float64 (``h = 1e-8`` is below float32's resolution): it raises
``ValueError`` when ``jax_enable_x64`` is off or the evaluator is float32. The command forces
float64 on, as ``calibrate-spring`` does.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import io
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baxter_jax.util.io import write_figure_atomic, write_json_atomic, write_text_atomic

DEFAULT_STEPS: tuple[float, ...] = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
# The runner's multistart defaults (baxter_jax.studies.optimization.DEFAULT_OPTIONS["multistart"]).
DEFAULT_N_STARTS = 32
DEFAULT_MAX_ITERATIONS = 200
CSV_COLUMNS: tuple[str, ...] = (
    "label",
    "gradient",
    "step",
    "iterations_total",
    "iterations_mean_per_lane",
    "iterations_max",
    "evaluations",
    "trial_evaluations",
    "line_search_evaluations",
    "fd_evaluations",
    "gradient_evaluations",
    "best_energy_J",
    "best_objective_J",
    "relative_change_vs_exact",
    "x_change_vs_exact",
    "lanes_converged",
    "distinct_minima",
    "wall_s",
    "wall_per_iteration_ms",
)

__all__ = [
    "DEFAULT_STEPS",
    "compile_solvers",
    "format_table",
    "parse_steps",
    "plot_stepsize",
    "stepsize_config",
    "stepsize_study",
    "write_outputs",
]


def parse_steps(text: str) -> tuple[float, ...]:
    """Comma-separated finite-difference steps, each a finite number in (0, 1)."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts:
        raise ValueError(f"expected comma-separated step sizes such as 1e-8,1e-6, got {text!r}")
    steps = []
    for p in parts:
        try:
            value = float(p)
        except ValueError:
            raise ValueError(f"step sizes must be numbers, got {p!r} in {text!r}") from None
        if not (math.isfinite(value) and 0.0 < value < 1.0):
            raise ValueError(f"step sizes must be finite numbers in (0, 1), got {p!r} in {text!r}")
        steps.append(value)
    return tuple(steps)


def _check_steps(steps: Sequence[float]) -> tuple[float, ...]:
    return parse_steps(",".join(repr(float(s)) for s in steps) if len(steps) else "")


def _label(step: float | None) -> str:
    return "exact" if step is None else f"{step:.0e}"


def _setting(
    problem: Any,
    evaluator: Any,
    config: Any,
    seed: int,
    step: float | None,
    width: np.ndarray,
) -> tuple[dict[str, Any], np.ndarray]:
    """One multistart run; its row (without the comparison to the exact run) and scaled x."""
    import jax

    from baxter_jax.optim import base, multistart
    from baxter_jax.studies.common import evaluate_record

    gradient = "exact" if step is None else "forward"
    config = dataclasses.replace(config, gradient=gradient, fd_step=step)
    t0 = time.perf_counter()
    out = base.run(
        multistart,
        jax.random.PRNGKey(seed),
        problem,
        config,
        max_steps=_max_steps(config),
        block_steps=base.DEFAULT_BLOCK_STEPS,
    )
    jax.block_until_ready(out.state)
    wall_s = time.perf_counter() - t0
    r = out.result
    d = problem.dim
    gev = int(r.n_gev)
    fd = d * gev if gradient == "forward" else 0
    iters = np.asarray(r.lane_iterations)
    record = evaluate_record(evaluator, r.x[:7], r.x[7:], name=_label(step))
    stops = collections.Counter(r.lane_reason)
    converged = sum(stops[multistart.LANE_REASONS[c]] for c in multistart.CONVERGED)
    row = {
        "label": _label(step),
        "gradient": gradient,
        "step": step,
        "iterations_total": int(iters.sum()),
        "iterations_mean_per_lane": float(iters.mean()),
        "iterations_max": int(iters.max()),
        "evaluations": int(r.n_fev),
        "trial_evaluations": int(r.n_fev_trial),
        "line_search_evaluations": int(r.n_fev) - int(r.n_fev_trial) - fd,
        "fd_evaluations": fd,
        "gradient_evaluations": gev,
        "best_energy_J": record["energy_J"],
        "best_objective_J": float(r.fun),
        "lanes_converged": int(converged),
        "lane_stops": dict(stops),
        "distinct_minima": len(r.minima),
        "wall_s": wall_s,
        "wall_per_iteration_ms": 1e3 * wall_s / max(int(iters.sum()), 1),
        "B": np.asarray(r.x[:7]).tolist(),
        "C": np.asarray(r.x[7:]).tolist(),
    }
    z = np.asarray(problem.to_scaled(np.asarray(r.x)))
    return row, z / width


def _max_steps(config: Any) -> int:
    return -(-config.max_iterations // config.iterations_per_step)


def _warm_up(problem: Any, config: Any, seed: int, gradient: str) -> float:
    """Compile one gradient mode's init and block of steps, the programs that :func:`_setting`
    runs (fd_step is traced: one compile serves all h); seconds."""
    import jax

    from baxter_jax.optim import base, multistart

    t0 = time.perf_counter()
    c = dataclasses.replace(
        config, gradient=gradient, fd_step=None if gradient == "exact" else 1e-6
    )
    out = base.run(
        multistart, jax.random.PRNGKey(seed), problem, c, max_steps=1,
        block_steps=base.DEFAULT_BLOCK_STEPS,
    )  # fmt: skip
    jax.block_until_ready(out.state)
    return time.perf_counter() - t0


def compile_solvers(
    presets: Sequence[str], evaluator: Any, config: Any, seed: int = 0
) -> dict[str, float]:
    """Compile every preset's exact and finite-difference solvers before the timed runs, side by
    side in threads (:func:`baxter_jax.util.parallel.run_grouped`; presets whose problems share
    programs one after another); the seconds spent per preset. The settings themselves then run
    one at a time, so their wall times are not shared with other work."""
    from baxter_jax.optim import base
    from baxter_jax.problem import make_problem
    from baxter_jax.util.parallel import run_grouped

    problems = {p: make_problem(p, evaluator) for p in presets}
    items = [(p, g) for p in presets for g in ("exact", "forward")]
    seconds = run_grouped(
        items,
        lambda item: (base.program_key(problems[item[0]]), item[1]),
        lambda item: _warm_up(problems[item[0]], config, seed, item[1]),
    )
    out = dict.fromkeys(presets, 0.0)
    for (preset, _), s in zip(items, seconds, strict=True):
        out[preset] += s
    return out


def stepsize_config(
    n_starts: int, max_iterations: int, options: dict[str, Any] | None = None
) -> Any:
    """The study's multistart Config: its defaults, then ``options`` (checked), then the counts."""
    from baxter_jax.optim import multistart

    options = dict(options or {})
    for key in ("gradient", "fd_step"):
        if key in options:
            raise ValueError(f"options may not set {key!r}: the study sets it per setting")
    merged = {
        "n_sobol": 512,
        "n_uniform": 512,
        "iterations_per_step": 5,
        **options,
        "n_starts": n_starts,
        "max_iterations": max_iterations,
    }
    return multistart.Config.from_dict(merged)


def stepsize_study(
    steps: Sequence[float] = DEFAULT_STEPS,
    *,
    preset: str = "paper",
    seed: int = 0,
    n_starts: int = DEFAULT_N_STARTS,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    evaluator: Any = None,
    options: dict[str, Any] | None = None,
    progress: bool = False,
    compile_s: float | None = None,
) -> dict[str, Any]:
    """Multistart with forward differences at each step ``h`` and with exact gradients.

    Args:
        steps: relative finite-difference steps h in (0, 1) (fmincon's convention).
        preset: 'paper', 'paper-t5' or 'strict' (see :mod:`baxter_jax.problem`).
        seed: PRNG seed of the trial points; the same for every setting.
        n_starts: local searches (lanes).
        max_iterations: iterations per lane.
        evaluator: a float64 :class:`~baxter_jax.energy.Evaluator` (default: ``evaluator_for()``
            in float64).
        options: further multistart ``Config`` fields (e.g. ``{"n_sobol": 64, "n_uniform": 0}``);
            ``gradient`` and ``fd_step`` are set by the study.
        progress: one line per setting on stderr.
        compile_s: the solvers were compiled already (:func:`compile_solvers`) in this many
            seconds; None: compile them first.

    Returns:
        dict with ``rows`` (one per step, then the ``exact`` row), ``exact`` (that row),
        ``summary`` (derived numbers), ``text`` (the explanation), ``config``, ``model``,
        ``preset``, ``seed``, ``compile_s`` and ``wall_s``.
    """
    import jax

    from baxter_jax.problem import PRESETS, make_problem
    from baxter_jax.studies.common import evaluator_for

    if not jax.config.jax_enable_x64:
        raise ValueError(
            "the step-size study is defined in float64 (h = 1e-8 is below float32's resolution): "
            "enable jax_enable_x64 (the `baxter-jax stepsize` command does this itself)"
        )
    steps = _check_steps(steps)
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
    evaluator = evaluator if evaluator is not None else evaluator_for(dtype="float64")
    if evaluator.dtype != "float64":
        raise ValueError(f"the step-size study needs a float64 evaluator, got {evaluator.dtype}")
    config = stepsize_config(n_starts, max_iterations, options)

    t_start = time.perf_counter()
    problem = make_problem(preset, evaluator)
    lower, upper = (np.asarray(b) for b in problem.scaled_bounds())
    width = upper - lower
    if compile_s is None:
        if progress:
            sys.stderr.write("stepsize: compiling the exact and finite-difference solvers...\n")
        compile_s = compile_solvers([preset], evaluator, config, seed)[preset]
    rows: list[dict[str, Any]] = []
    zs: list[np.ndarray] = []
    for step in (*steps, None):
        row, z = _setting(problem, evaluator, config, seed, step, width)
        rows.append(row)
        zs.append(z)
        if progress:
            sys.stderr.write(
                f"stepsize {row['label']:>6}: {row['iterations_total']} iterations, "
                f"{row['evaluations']} evaluations, E = {row['best_energy_J']:.6f} J, "
                f"{row['wall_s']:.1f} s\n"
            )
            sys.stderr.flush()
    exact, z_exact = rows[-1], zs[-1]
    for row, z in zip(rows, zs, strict=True):
        row["relative_change_vs_exact"] = (row["best_energy_J"] - exact["best_energy_J"]) / exact[
            "best_energy_J"
        ]
        row["x_change_vs_exact"] = float(np.max(np.abs(z - z_exact)))
    summary = _summarize(rows, problem.dim)
    return {
        "preset": preset,
        "seed": int(seed),
        "steps": list(steps),
        "rows": rows,
        "exact": exact,
        "summary": summary,
        "text": _explain(rows, summary, problem.dim),
        "config": {**dataclasses.asdict(config), "gradient": "forward/exact", "fd_step": None},
        "model": evaluator.settings(),
        "compile_s": compile_s,
        "wall_s": time.perf_counter() - t_start,
    }


def _pct(new: float, old: float) -> float:
    return 100.0 * (new - old) / old if old else math.nan


def _summarize(rows: list[dict[str, Any]], d: int) -> dict[str, Any]:
    """Numbers behind the text: smallest vs largest step, the exact run, the spread over h."""
    fd = [r for r in rows if r["gradient"] == "forward"]
    exact = rows[-1]
    out: dict[str, Any] = {"d": d}
    if fd:
        small, large = min(fd, key=lambda r: r["step"]), max(fd, key=lambda r: r["step"])
        energies = np.array([r["best_energy_J"] for r in fd])
        iters = [r["iterations_total"] for r in fd]
        rises = [
            fd[i]["step"]
            for i in range(1, len(fd))
            if fd[i]["iterations_total"] > fd[i - 1]["iterations_total"]
        ]
        out.update(
            {
                "smallest_step": small["step"],
                "largest_step": large["step"],
                "iterations_change_percent_largest_vs_smallest": _pct(
                    large["iterations_total"], small["iterations_total"]
                ),
                "energy_change_percent_largest_vs_smallest": _pct(
                    large["best_energy_J"], small["best_energy_J"]
                ),
                "max_abs_energy_change_percent_vs_exact": float(
                    100 * max(abs(r["relative_change_vs_exact"]) for r in fd)
                ),
                "energy_spread_percent_over_steps": float(
                    100 * (energies.max() - energies.min()) / exact["best_energy_J"]
                ),
                "fewest_iterations_step": fd[int(np.argmin(iters))]["step"],
                "lowest_energy_step": fd[int(np.argmin(energies))]["step"],
                "iterations_rise_at": rises,
                "exact_iterations_vs_smallest_percent": _pct(
                    exact["iterations_total"], small["iterations_total"]
                ),
                "exact_evaluations_vs_smallest_percent": _pct(
                    exact["evaluations"], small["evaluations"]
                ),
                "exact_wall_vs_smallest_percent": _pct(exact["wall_s"], small["wall_s"]),
                "fd_share_of_evaluations_mean": float(
                    np.mean([r["fd_evaluations"] / max(r["evaluations"], 1) for r in fd])
                ),
            }
        )
    return out


def _explain(rows: list[dict[str, Any]], s: dict[str, Any], d: int) -> str:
    """A short explanation of the study's outcome, computed from the numbers."""
    exact = rows[-1]
    lines = [
        (
            f"exact autodiff gradients: {exact['iterations_total']} iterations "
            f"({exact['iterations_mean_per_lane']:.1f} per lane), {exact['evaluations']} "
            f"evaluations + {exact['gradient_evaluations']} reverse-mode gradients, "
            f"E = {exact['best_energy_J']:.6f} J, {exact['wall_s']:.1f} s."
        )
    ]
    if "smallest_step" not in s:
        return "\n".join(lines)
    lo, hi = _label(s["smallest_step"]), _label(s["largest_step"])
    di, de = (
        s["iterations_change_percent_largest_vs_smallest"],
        s["energy_change_percent_largest_vs_smallest"],
    )
    lines.append(
        f"h={hi} {'cut' if di < 0 else 'raised'} iterations by {abs(di):.1f} % vs h={lo} and "
        f"changed the optimum by {de:+.2e} % (the study: 1e-2 cut iterations by > 80 % and "
        f"changed the optimum by < 8.5e-4 %)."
    )
    rises = s["iterations_rise_at"]
    lines.append(
        "iterations rose (vs the next smaller step) at h = "
        + (", ".join(_label(h) for h in rises) if rises else "none of the steps")
        + " (the study: at 1e-5)."
    )
    lines.append(
        f"over the steps the optimum moved by at most {s['max_abs_energy_change_percent_vs_exact']:.2e} % "
        f"from the exact-gradient one (spread {s['energy_spread_percent_over_steps']:.2e} %); "
        f"lowest energy at h={_label(s['lowest_energy_step'])}, fewest iterations at "
        f"h={_label(s['fewest_iterations_step'])}."
    )
    fd = [r for r in rows if r["gradient"] == "forward"]
    per_iter = np.mean([r["evaluations"] / max(r["iterations_total"], 1) for r in fd])
    lines.append(
        f"cost: a forward-difference gradient is d = {d} extra evaluations, "
        f"{100 * s['fd_share_of_evaluations_mean']:.0f} % of all evaluations on average "
        f"(about {per_iter:.1f} evaluations per iteration with FD vs "
        f"{exact['evaluations'] / max(exact['iterations_total'], 1):.1f} with exact gradients); "
        f"wall time per iteration {np.mean([r['wall_per_iteration_ms'] for r in fd]):.2f} ms (FD, "
        f"mean over h) vs {exact['wall_per_iteration_ms']:.2f} ms (exact)."
    )
    gap = s["max_abs_energy_change_percent_vs_exact"]
    best_e = min(fd, key=lambda r: r["best_energy_J"])
    best_i = min(fd, key=lambda r: r["iterations_total"])
    cheap = min(fd, key=lambda r: r["evaluations"])
    d_best = _pct(exact["best_energy_J"], best_e["best_energy_J"])
    settled = gap < 0.1 and exact["iterations_total"] <= 1.1 * best_i["iterations_total"]
    lines.append(
        f"does autodiff make the step-size question disappear? {'yes' if settled else 'partly'}: "
        f"the exact-gradient optimum is {abs(d_best):.2e} % "
        f"{'above' if d_best > 0 else 'below'} the best FD one (h={best_e['label']}) and within "
        f"{gap:.2e} % of every FD optimum, with {exact['iterations_total']} iterations (fewest "
        f"with FD: {best_i['iterations_total']} at h={best_i['label']}) and "
        f"{exact['evaluations']} evaluations + {exact['gradient_evaluations']} gradients (cheapest "
        f"FD run: {cheap['evaluations']} evaluations at h={cheap['label']}); wall time exact "
        f"{exact['wall_s']:.1f} s vs FD {min(r['wall_s'] for r in fd):.1f}-"
        f"{max(r['wall_s'] for r in fd):.1f} s."
    )
    return "\n".join(lines)


# ---- outputs -----------------------------------------------------------------------------------


def plot_stepsize(rec: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Fig. 14 analogue: iterations, evaluations, final energy vs h (log x); exact as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fd = [r for r in rec["rows"] if r["gradient"] == "forward"]
    exact = rec["exact"]
    h = [r["step"] for r in fd]
    panels = (
        ("iterations_total", "iterations (total over lanes)"),
        ("evaluations", "function evaluations"),
        ("best_energy_J", "final energy (J)"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.6))
    for ax, (key, label) in zip(axes, panels, strict=True):
        ax.plot(h, [r[key] for r in fd], "o-", label="forward differences")
        ax.axhline(exact[key], color="C3", ls="--", lw=1.2, label="exact gradient")
        ax.set_xscale("log")
        ax.set_xlabel("finite-difference step h")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        if key == "best_energy_J":
            ax.ticklabel_format(axis="y", useOffset=False)
    axes[0].legend(frameon=False)
    fig.suptitle(
        f"Step-size study: multistart, preset '{rec['preset']}', seed {rec['seed']}, "
        f"{rec['config']['n_starts']} starts"
    )
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_figure_atomic(fig, out, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return out


def write_outputs(out_dir: str, rec: dict[str, Any], config: dict[str, Any]) -> None:
    """results.json, results.csv, config.json and stepsize.png in ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    write_json_atomic(os.path.join(out_dir, "results.json"), rec)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(CSV_COLUMNS)
    for row in rec["rows"]:
        writer.writerow(["" if row[k] is None else row[k] for k in CSV_COLUMNS])
    write_text_atomic(os.path.join(out_dir, "results.csv"), buffer.getvalue())
    write_json_atomic(os.path.join(out_dir, "config.json"), config)
    plot_stepsize(rec, os.path.join(out_dir, "stepsize.png"))


def format_table(rec: dict[str, Any]) -> str:
    lines = [
        (
            f"{'step':>7}{'iters':>8}{'per lane':>9}{'evals':>9}{'FD evals':>9}{'grads':>7}"
            f"{'energy (J)':>13}{'rel. change':>13}{'wall (s)':>9}"
        )
    ]
    for r in rec["rows"]:
        lines.append(
            f"{r['label']:>7}{r['iterations_total']:>8}{r['iterations_mean_per_lane']:>9.1f}"
            f"{r['evaluations']:>9}{r['fd_evaluations']:>9}{r['gradient_evaluations']:>7}"
            f"{r['best_energy_J']:>13.6f}{r['relative_change_vs_exact']:>13.2e}{r['wall_s']:>9.1f}"
        )
    return "\n".join(lines)
