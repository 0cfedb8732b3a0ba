"""Sensitivity of the trajectory energy over a preset's box, and the `baxter-jax sensitivity` command.

The 14 variables are x = (B_1..B_7, C_1..C_7) of the S-curves (docs/trajectories.md), uniform on the box of a
formulation preset (`params.box_bounds`); the output is the energy E (J) of the default task.

- :func:`energy_gradient_sensitivity`: exact dE/dx (reverse mode, `Evaluator.energy_and_grad`) at N
  points; per-variable statistics on the raw variables and on the study's scaled ones
  (u = B * 1e4, C * 1e2, Eqs. 17-18), the DGSM and its bound on the total Sobol' index.
- :func:`energy_sobol`: first-order and total Sobol' indices of E from the Saltelli design
  (N (d + 2) batched `Evaluator.evaluate` calls), with the constraints of docs/cost-and-constraints.md (torque, velocity,
  arrival) reported beside them as the fraction of sampled points that satisfy each.
- :func:`study_claims`: whether the study's sensitivity claims (docs/study.md: dE/dB dominates dE/dC;
  B1 and B2, i.e. S0 and S1, dominate) hold for a per-variable measure, computed from the numbers.

`--function ishigami` runs the same command path on the Ishigami function (a = 7, b = 0.1) and
compares with its analytic indices: a self-check of the estimators.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import norm

from baxter_jax import params
from baxter_jax.choices import (
    SENSITIVITY_FUNCTIONS,
    SENSITIVITY_METHODS,
    SENSITIVITY_SAMPLINGS,
)
from baxter_jax.energy import Evaluator
from baxter_jax.problem import PRESETS, SCALE, VARIABLE_NAMES, Formulation
from baxter_jax.sensitivity import (
    GradientResult,
    SobolResult,
    gradient_sensitivity,
    sobol_analyze,
    sobol_design,
    sobol_indices,
)
from baxter_jax.sensitivity._common import check_n, padded_chunks
from baxter_jax.sensitivity.analytic import (
    ISHIGAMI_LOWER,
    ISHIGAMI_UPPER,
    ishigami,
    ishigami_dgsm,
    ishigami_indices,
)
from baxter_jax.studies.common import evaluator_for
from baxter_jax.util.io import write_json_atomic, write_text_atomic
from baxter_jax.util.progress import ProgressBar

METHODS = SENSITIVITY_METHODS
FUNCTIONS = SENSITIVITY_FUNCTIONS
SAMPLINGS = SENSITIVITY_SAMPLINGS
ISHIGAMI_NAMES: tuple[str, ...] = ("x1", "x2", "x3")


def energy_box(preset: str) -> tuple[np.ndarray, np.ndarray]:
    """The preset's box as (lower, upper), each (14,): B_s0..B_w2 then C_s0..C_w2."""
    return Formulation(preset).bounds()


def _default_evaluator(backend: str = "rnea") -> Evaluator:
    """The default task and model, in float64 when 64-bit JAX is on, else float32."""
    return evaluator_for(backend=backend)


def _check_choice(value: str, choices: Sequence[str], what: str) -> str:
    if value not in choices:
        raise ValueError(f"unknown {what} {value!r}; expected one of {tuple(choices)}")
    return value


def energy_gradient_sensitivity(
    preset: str,
    n: int,
    *,
    seed: int = 0,
    method: str = "sobol",
    evaluator=None,
    progress: bool = False,
) -> GradientResult:
    """Exact-gradient global sensitivity (DGSM) of the energy over a preset's box.

    Args:
        preset: 'paper', 'paper-t5' or 'strict' (the box of `params.box_bounds`).
        n: number of sample points N >= 2 (a power of 2 for method='sobol').
        seed: seed of the sample.
        method: 'sobol' (scrambled Sobol' points) or 'uniform' (i.i.d., as the study).
        evaluator: an `Evaluator` (default: the default task, float64 under 64-bit JAX, else
            float32); its `grad_chunk_size` sets the points per compiled call.
        progress: draw a progress bar on stderr.

    Returns:
        A `GradientResult` over the 14 variables B_s0..B_w2, C_s0..C_w2 (raw units: J per unit of B_i or
        C_i; `scaled`: J per unit of B_i * 1e4 or C_i * 1e2), with the samples kept (`points`
        (N, 14), `values` (N,) in J, `gradients` (N, 14)).
    """
    lower, upper = energy_box(preset)
    _check_choice(method, SAMPLINGS, "sampling method")
    n = check_n(n, "n (number of sample points)")
    ev = evaluator if evaluator is not None else _default_evaluator()
    chunk = int(ev.grad_chunk_size)
    bar = ProgressBar("dE/dx", -(-n // min(chunk, n)), unit=" chunks") if progress else None
    j = params.N_JOINTS

    def value_and_grad(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with warnings.catch_warnings():
            # the paper-t5 box reaches past Eqs. 11-15 by design; the warning would repeat per chunk
            warnings.filterwarnings("ignore", message="coefficients outside the study's bounds")
            e, g_b, g_c = ev.energy_and_grad(x[:, :j], x[:, j:])
        if bar is not None:
            bar.update()
        return e, np.concatenate([g_b, g_c], axis=1)

    return gradient_sensitivity(
        value_and_grad,
        lower,
        upper,
        n,
        names=VARIABLE_NAMES,
        method=method,
        seed=seed,
        chunk_size=chunk,
        scale=SCALE,
        keep_samples=True,
    )


def gradient_confidence(
    result: GradientResult,
    *,
    n_bootstrap: int = 100,
    confidence: float = 0.95,
    seed: int = 1,
) -> dict[str, Any]:
    """Bootstrap confidence intervals of mean |df/dx_i| and of the DGSM bound on S_Ti.

    Rows of the kept samples are resampled; the half-width is z * std of the bootstrap estimates
    (the convention of the Sobol' CIs). Needs a result with samples (`keep_samples=True`).
    Returns JSON-ready lists: `raw_mean_abs_ci`, `scaled_mean_abs_ci` (or None) and
    `total_index_bound_ci`, each (d, 2) as (low, high).
    """
    if result.gradients is None or result.values is None:
        raise ValueError("gradient_confidence needs a GradientResult with samples (keep_samples)")
    if n_bootstrap < 2:
        raise ValueError(f"n_bootstrap must be >= 2; got {n_bootstrap}")
    g, v = result.gradients, result.values
    n = v.shape[0]
    width2 = (result.upper - result.lower) ** 2
    rng = np.random.default_rng(seed)
    mean_abs = np.empty((n_bootstrap, g.shape[1]))
    bound = np.empty_like(mean_abs)
    for k in range(n_bootstrap):
        rows = rng.integers(n, size=n)
        gk = g[rows]
        mean_abs[k] = np.abs(gk).mean(axis=0)
        var = np.var(v[rows], ddof=1)
        bound[k] = (gk**2).mean(axis=0) * width2 / (math.pi**2 * var) if var > 0 else np.inf
    z = float(norm.ppf(0.5 + confidence / 2.0))

    def interval(estimate: np.ndarray, samples: np.ndarray) -> np.ndarray:
        half = z * samples.std(axis=0, ddof=1)
        return np.stack([estimate - half, estimate + half], axis=1)

    raw = interval(result.raw.mean_abs, mean_abs)
    return {
        "confidence": float(confidence),
        "n_bootstrap": int(n_bootstrap),
        "raw_mean_abs_ci": raw.tolist(),
        "scaled_mean_abs_ci": None
        if result.scale is None
        else (raw / result.scale[:, None]).tolist(),
        "total_index_bound_ci": interval(result.total_index_bound, bound).tolist(),
    }


# ---- energy: Sobol' indices ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class EnergySobolResult(SobolResult):
    """A `SobolResult` of the energy with the constraints of the sample reported beside it.

    Extra attributes:
        preset: the formulation preset whose box was sampled.
        constraints: JSON-ready dict: `n_points` (all N (d + 2) evaluated points, each uniform on
            the box), the fraction of points within the torque, velocity and arrival limits and
            within all three (`feasible_fraction`), and per joint the fraction violating each limit
            (`violation_fraction_per_joint`), plus the energy's min / mean / max over the points (J).
    """

    preset: str = "paper"
    constraints: dict[str, Any] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {**super().to_dict(), "preset": self.preset, "constraints": self.constraints}


def _evaluate_reports(ev, points: np.ndarray, bar: ProgressBar | None) -> dict[str, np.ndarray]:
    """`ev.evaluate` over points (n, 14), one chunk per call (all calls of one shape)."""
    j = params.N_JOINTS
    parts: list[Any] = []
    for chunk, n_valid in padded_chunks(points, int(ev.chunk_size)):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="coefficients outside the study's bounds")
            report = ev.evaluate(chunk[:, :j], chunk[:, j:])
        parts.append([np.asarray(x)[:n_valid] for x in report])
        if bar is not None:
            bar.update()
    return {name: np.concatenate([p[k] for p in parts]) for k, name in enumerate(report._fields)}


def _constraint_summary(reports: dict[str, np.ndarray]) -> dict[str, Any]:
    torque = reports["peak_abs_torque_Nm"] <= np.array(params.TORQUE_LIMIT_NM)
    velocity = reports["peak_abs_velocity_rad_s"] <= np.array(params.VELOCITY_LIMIT_RAD_S)
    arrival = reports["arrival_error_deg"] <= params.ARRIVAL_TOLERANCE_DEG
    ok = {
        "torque": reports["torque_limit_ok"],
        "velocity": reports["velocity_limit_ok"],
        "arrival": reports["arrival_ok"],
    }
    ok["all"] = ok["torque"] & ok["velocity"] & ok["arrival"]
    energy = reports["energy_J"]
    return {
        "n_points": int(energy.shape[0]),
        "feasible_fraction": {k: float(np.mean(v)) for k, v in ok.items()},
        "violation_fraction_per_joint": {
            "joints": list(params.JOINT_NAMES),
            "torque": (1.0 - torque.mean(axis=0)).tolist(),
            "velocity": (1.0 - velocity.mean(axis=0)).tolist(),
            "arrival": (1.0 - arrival.mean(axis=0)).tolist(),
        },
        "limits": {
            "torque_Nm": list(params.TORQUE_LIMIT_NM),
            "velocity_rad_s": list(params.VELOCITY_LIMIT_RAD_S),
            "arrival_deg": params.ARRIVAL_TOLERANCE_DEG,
        },
        "energy_J": {
            "min": float(energy.min()),
            "mean": float(energy.mean()),
            "max": float(energy.max()),
        },
    }


def energy_sobol(
    preset: str,
    n: int,
    *,
    seed: int = 0,
    n_bootstrap: int = 100,
    evaluator=None,
    confidence: float = 0.95,
    bootstrap_seed: int = 1,
    progress: bool = False,
) -> EnergySobolResult:
    """First-order (Saltelli 2010) and total (Jansen) Sobol' indices of the energy over a box.

    Args:
        preset: 'paper', 'paper-t5' or 'strict' (the box of `params.box_bounds`).
        n: base sample size N >= 2 (a power of 2 recommended); N (14 + 2) evaluations.
        seed: seed of the scrambled Sobol' design.
        n_bootstrap, confidence, bootstrap_seed: the bootstrap CIs (see `sobol_analyze`).
        evaluator: an `Evaluator` (default as in :func:`energy_gradient_sensitivity`); its
            `chunk_size` sets the points per compiled call.
        progress: draw a progress bar on stderr.

    Returns:
        An :class:`EnergySobolResult` (a `SobolResult` over B_s0..B_w2, C_s0..C_w2 plus the constraints).
    """
    lower, upper = energy_box(preset)
    design = sobol_design(seed, lower, upper, n)
    ev = evaluator if evaluator is not None else _default_evaluator()
    points = design.points()
    n_chunks = -(-points.shape[0] // min(int(ev.chunk_size), points.shape[0]))
    bar = ProgressBar("E(x)", n_chunks, unit=" chunks") if progress else None
    reports = _evaluate_reports(ev, points, bar)
    f_a, f_b, f_ab = design.split(reports["energy_J"])
    base = sobol_analyze(
        f_a,
        f_b,
        f_ab,
        names=VARIABLE_NAMES,
        n_bootstrap=n_bootstrap,
        confidence=confidence,
        seed=bootstrap_seed,
    )
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(SobolResult)}
    return EnergySobolResult(**fields, preset=preset, constraints=_constraint_summary(reports))


# ---- rankings and the study's claims ---------------------------------------------------------


def ranking(names: Sequence[str], values: Any) -> list[str]:
    """Names sorted by decreasing value."""
    v = np.asarray(values, dtype=np.float64)
    return [names[i] for i in np.argsort(-v, kind="stable")]


def study_claims(names: Sequence[str], values: Any, ci: Any | None = None) -> dict[str, Any]:
    """Whether the study's sensitivity claims hold for one per-variable measure (14 values).

    Claims (docs/study.md): (1) dE/dB dominates dE/dC: the B's carry more than half of the measure
    (negative estimates, possible for first-order Sobol' indices, count as 0); also reported:
    whether every B exceeds every C. (2) B1 and B2 (S0, S1) dominate: they are the top two of all
    14. With `ci` ((14, 2) as (low, high)) it also says whether the top two are separated from the
    third by their intervals (lower end of the second > upper end of the third).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (len(VARIABLE_NAMES),) or tuple(names) != VARIABLE_NAMES:
        raise ValueError(f"study_claims needs the 14 variables {VARIABLE_NAMES}; got {names}")
    j = params.N_JOINTS
    pos = np.clip(v, 0.0, None)
    total = pos.sum()
    order = np.argsort(-v, kind="stable")
    top_two = [names[i] for i in order[:2]]
    out: dict[str, Any] = {
        "b_share": float(pos[:j].sum() / total) if total > 0 else float("nan"),
        "b_dominates_c": bool(pos[:j].sum() > pos[j:].sum()),
        "every_b_above_every_c": bool(v[:j].min() > v[j:].max()),
        "top_two": top_two,
        "b1_b2_dominate": set(top_two) == set(VARIABLE_NAMES[:2]),
        "rank_of_b1": int(np.flatnonzero(order == 0)[0]) + 1,
        "rank_of_b2": int(np.flatnonzero(order == 1)[0]) + 1,
    }
    if ci is not None:
        c = np.asarray(ci, dtype=np.float64)
        out["top_two_separated_by_ci"] = bool(c[order[1], 0] > c[order[2], 1])
    return out


# ---- records and outputs ----------------------------------------------------------------------


def run_sensitivity(
    function: str,
    method: str,
    n: int,
    *,
    preset: str | None = None,
    sampling: str = "sobol",
    seed: int = 0,
    n_bootstrap: int = 100,
    evaluator: Evaluator | None = None,
    progress: bool = False,
) -> tuple[Any, dict[str, Any]]:
    """One sensitivity analysis and its JSON record: (result, record).

    Args:
        function: 'energy' (over a preset's box) or 'ishigami' (the estimators' self-check).
        method: 'gradient' (exact-gradient statistics and DGSM) or 'sobol' (Saltelli/Jansen).
        n: base sample size N >= 2.
        preset: the energy's box (default 'paper'); must be None for 'ishigami'.
        sampling: points of the gradient method, 'sobol' or 'uniform'.
        seed: seed of the sample (the bootstrap of the gradient CIs uses seed + 1).
        n_bootstrap: bootstrap resamples of the CIs.
        evaluator: the energy's Evaluator (default :func:`~baxter_jax.studies.common.evaluator_for`).
        progress: progress bar on stderr.
    """
    _check_choice(method, METHODS, "method")
    _check_choice(function, FUNCTIONS, "function")
    _check_choice(sampling, SAMPLINGS, "sampling")
    if function == "ishigami" and preset is not None:
        raise ValueError("--preset applies to --function energy only (ishigami is on [-pi, pi]^3)")
    if function == "energy":
        preset = preset or "paper"
        _check_choice(preset, PRESETS, "preset")
        evaluator = evaluator if evaluator is not None else _default_evaluator()
    if n < 2:
        raise ValueError(f"--samples must be an integer N >= 2, got {n}")
    start = time.perf_counter()
    if function == "energy" and method == "gradient":
        result = energy_gradient_sensitivity(
            preset, n, seed=seed, method=sampling, evaluator=evaluator, progress=progress
        )
    elif function == "energy":
        result = energy_sobol(
            preset, n, seed=seed, n_bootstrap=n_bootstrap, evaluator=evaluator, progress=progress
        )
    elif method == "gradient":
        result = gradient_sensitivity(
            ishigami,
            ISHIGAMI_LOWER,
            ISHIGAMI_UPPER,
            n,
            scalar=True,
            names=ISHIGAMI_NAMES,
            method=sampling,
            seed=seed,
            keep_samples=True,
        )
    else:
        result = sobol_indices(
            ishigami,
            ISHIGAMI_LOWER,
            ISHIGAMI_UPPER,
            n,
            names=ISHIGAMI_NAMES,
            seed=seed,
            n_bootstrap=n_bootstrap,
        )
    wall_s = time.perf_counter() - start
    record = build_record(
        function,
        method,
        result,
        evaluator,
        wall_s,
        preset=preset,
        seed=seed,
        n_bootstrap=n_bootstrap,
    )
    return result, record


def build_record(
    function: str,
    method: str,
    result: Any,
    evaluator: Evaluator | None,
    wall_s: float,
    *,
    preset: str | None,
    seed: int,
    n_bootstrap: int,
) -> dict[str, Any]:
    """The JSON object of a run: the result, CIs, rankings and (energy) the study's claims."""
    energy = function == "energy"
    names = list(result.names)
    if method == "sobol":
        rec = {**result.to_dict(), "function": function, "method": "sobol"}
        measures = {"first_order": result.first_order, "total": result.total}
        cis = {"first_order": result.first_order_ci, "total": result.total_ci}
        if not energy:
            s1, st = ishigami_indices()
            rec["analytic"] = {"first_order": s1.tolist(), "total": st.tolist()}
            rec["max_abs_error"] = float(
                max(np.abs(result.first_order - s1).max(), np.abs(result.total - st).max())
            )
    else:
        rec = {
            **result.to_dict(),
            "function": function,
            "method": "gradient",
            "estimator": "dgsm",
            "n_evaluations": int(result.n_samples),
        }
        ci = gradient_confidence(result, n_bootstrap=n_bootstrap, seed=seed + 1)
        rec["ci"] = ci
        measures = {"raw_mean_abs": result.raw.mean_abs}
        cis = {"raw_mean_abs": np.array(ci["raw_mean_abs_ci"])}
        if result.scaled is not None:
            measures["scaled_mean_abs"] = result.scaled.mean_abs
            cis["scaled_mean_abs"] = np.array(ci["scaled_mean_abs_ci"])
        measures["total_index_bound"] = result.total_index_bound
        cis["total_index_bound"] = np.array(ci["total_index_bound_ci"])
        if energy:
            rec["units"] = {
                "raw": "J per unit of B_i or C_i",
                "scaled": "J per unit of B_i * 1e4 or C_i * 1e2",
            }
        else:
            rec["analytic"] = {"dgsm": ishigami_dgsm().tolist()}
    rec["rankings"] = {k: ranking(names, v) for k, v in measures.items()}
    if energy:
        rec["preset"] = preset
        rec["joints"] = list(params.JOINT_NAMES)
        rec["claims"] = {k: study_claims(names, v, cis[k]) for k, v in measures.items()}
        rec["evaluator"] = evaluator.settings()
    rec["wall_s"] = wall_s
    rec["evaluations_per_s"] = rec["n_evaluations"] / wall_s if wall_s > 0 else None
    return rec


def _csv_rows(rec: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    names = rec["names"]
    if rec["method"] == "sobol":
        header = ["variable", "S1", "S1_conf", "S1_low", "S1_high"]
        header += ["ST", "ST_conf", "ST_low", "ST_high"]
        rows = [
            [
                name,
                rec["first_order"][i],
                rec["first_order_conf"][i],
                *rec["first_order_ci"][i],
                rec["total"][i],
                rec["total_conf"][i],
                *rec["total_ci"][i],
            ]
            for i, name in enumerate(names)
        ]
        return header, rows
    levels = rec["raw"]["quantile_levels"]
    stats = [("raw", rec["raw"])] + ([("scaled", rec["scaled"])] if rec["scaled"] else [])
    header = ["variable"]
    for tag, _ in stats:
        header += [f"{tag}_{k}" for k in ("mean", "mean_abs", "mean_abs_low", "mean_abs_high")]
        header += [f"{tag}_std"] + [f"{tag}_q{round(100 * lv):02d}" for lv in levels]
    header += ["dgsm", "dgsm_stderr", "total_index_bound", "bound_low", "bound_high"]
    rows = []
    for i, name in enumerate(names):
        row: list[Any] = [name]
        for tag, s in stats:
            low, high = rec["ci"][f"{tag}_mean_abs_ci"][i]
            row += [s["mean"][i], s["mean_abs"][i], low, high, s["std"][i]]
            row += [q[i] for q in s["quantiles"]]
        row += [rec["dgsm"][i], rec["dgsm_stderr"][i], rec["total_index_bound"][i]]
        row += rec["ci"]["total_index_bound_ci"][i]
        rows.append(row)
    return header, rows


def write_outputs(
    out_dir: str | Path, rec: dict[str, Any], result, config: dict[str, Any]
) -> list[Path]:
    """Write results.json, results.csv, config.json and the PNG plots into out_dir."""
    from baxter_jax.sensitivity.plots import plot_gradient_sensitivity, plot_sobol

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "results.json", out / "results.csv", out / "config.json"]
    write_json_atomic(written[0], rec, indent=2)
    header, rows = _csv_rows(rec)
    buffer = io.StringIO()
    w = csv.writer(buffer)
    w.writerow(header)
    w.writerows(rows)
    write_text_atomic(written[1], buffer.getvalue())
    write_json_atomic(written[2], config, indent=2)
    energy = rec["function"] == "energy"
    where = f"'{rec['preset']}' box" if energy else "Ishigami, [-pi, pi]^3"
    if rec["method"] == "sobol":
        written.append(
            plot_sobol(
                result,
                out / "sobol.png",
                title=f"Sobol' indices of {'E' if energy else 'f'} ({where}, N = "
                f"{result.n_base}, {result.n_evaluations} evaluations)",
            )
        )
        return written
    if not energy:
        written.append(plot_gradient_sensitivity(result, out / "gradient.png", ylabels="df/dx_i"))
        return written
    j = params.N_JOINTS
    panels = [range(j), range(j, 2 * j)]
    titles = ["B (all joints)", "C (all joints)"]
    subtitle = f"{where}, N = {result.n_samples} {result.method} points"
    written.append(
        plot_gradient_sensitivity(
            result,
            out / "gradient_raw.png",
            panels=panels,
            panel_titles=titles,
            ylabels=["dE/dB_i (J per unit of B_i)", "dE/dC_i (J per unit of C_i)"],
            title=f"Exact gradient of E, raw variables ({subtitle})",
        )
    )
    written.append(
        plot_gradient_sensitivity(
            result,
            out / "gradient_scaled.png",
            panels=panels,
            panel_titles=titles,
            ylabels=["dE/d(1e4 B_i) (J per unit)", "dE/d(1e2 C_i) (J per unit)"],
            scaled=True,
            title=f"Exact gradient of E, scaled variables u = 1e4 B, 1e2 C ({subtitle})",
        )
    )
    return written


def _pm(value: float, low: float, high: float) -> str:
    return f"{value:.4g} [{low:.4g}, {high:.4g}]"


_MEASURE_TITLES = {
    "first_order": "first-order S_i",
    "total": "total S_Ti",
    "raw_mean_abs": "mean |dE/dx_i|, raw (J per unit of B_i, C_i)",
    "scaled_mean_abs": "mean |dE/du_i|, scaled u = 1e4 B, 1e2 C (J per unit)",
    "total_index_bound": "DGSM bound on S_Ti (scale-free)",
}
_GENERIC_TITLES = {**_MEASURE_TITLES, "raw_mean_abs": "mean |df/dx_i|"}


def format_summary(rec: dict[str, Any]) -> str:
    """The text summary: a table, the rankings with CIs and (energy) the study's claims."""
    energy = rec["function"] == "energy"
    titles = _MEASURE_TITLES if energy else _GENERIC_TITLES
    names = rec["names"]
    pct = round(100 * (rec["confidence"] if rec["method"] == "sobol" else rec["ci"]["confidence"]))
    lines = []
    what = f"energy E over the '{rec['preset']}' box" if energy else "Ishigami (a = 7, b = 0.1)"
    if rec["method"] == "sobol":
        lines.append(
            f"Sobol' indices of {what}: N = {rec['n_base']}, {rec['n_evaluations']} evaluations "
            f"in {rec['wall_s']:.1f} s; {pct} % bootstrap CIs ({rec['n_bootstrap']} resamples)"
        )
        lines.append(f"output mean {rec['output_mean']:.6g}, variance {rec['output_variance']:.6g}")
        values = {"first_order": rec["first_order"], "total": rec["total"]}
        cis = {"first_order": rec["first_order_ci"], "total": rec["total_ci"]}
    else:
        lines.append(
            f"Exact-gradient sensitivity of {what}: N = {rec['n_samples']} {rec['sampling']} "
            f"points in {rec['wall_s']:.1f} s; {pct} % bootstrap CIs"
        )
        lines.append(f"output mean {rec['output_mean']:.6g}, variance {rec['output_variance']:.6g}")
        values = {k: rec[k]["mean_abs"] for k in ("raw", "scaled") if rec[k] is not None}
        values = {f"{k}_mean_abs": v for k, v in values.items()}
        values["total_index_bound"] = rec["total_index_bound"]
        cis = {k: rec["ci"][f"{k}_ci"] for k in values}
        d = "dE/dx" if energy else "df/dx"
        lines.append(
            f"{'variable':<10}{'mean ' + d:>13}{'std':>12}" + "".join(f"{k:>20}" for k in values)
        )
        for i, name in enumerate(names):
            lines.append(
                f"{name:<10}{rec['raw']['mean'][i]:>13.4g}{rec['raw']['std'][i]:>12.4g}"
                + "".join(f"{values[k][i]:>20.4g}" for k in values)
            )
    for key in values:
        order = np.argsort(-np.asarray(values[key]), kind="stable")
        ranked = ", ".join(f"{names[i]} {_pm(values[key][i], *cis[key][i])}" for i in order)
        lines.append(f"ranking by {titles[key]}: {ranked}")
    if not energy and "max_abs_error" in rec:
        a = rec["analytic"]
        lines.append(
            f"analytic S_i = {np.round(a['first_order'], 4).tolist()}, S_Ti = "
            f"{np.round(a['total'], 4).tolist()}; largest deviation {rec['max_abs_error']:.4f}"
        )
    if not energy and "max_abs_error" not in rec:
        lines.append(
            f"analytic DGSM nu_i = {np.round(rec['analytic']['dgsm'], 4).tolist()}; "
            f"estimated {np.round(rec['dgsm'], 4).tolist()}"
        )
    if energy:
        c = rec.get("constraints")
        if c:
            f = c["feasible_fraction"]
            lines.append(
                f"constraints over the {c['n_points']} points (not part of E): within torque limits "
                f"{100 * f['torque']:.1f} %, velocity {100 * f['velocity']:.1f} %, arrival "
                f"{100 * f['arrival']:.1f} %, all three {100 * f['all']:.1f} %; E from "
                f"{c['energy_J']['min']:.3f} to {c['energy_J']['max']:.3f} J"
            )
        lines.append(
            "the study's claims (docs/study.md: dE/dB dominates dE/dC; B1, B2 (s0, s1) dominate), "
            "by measure:"
        )
        yes = lambda flag: "holds" if flag else "does NOT hold"
        for key, cl in rec["claims"].items():
            sep = cl.get("top_two_separated_by_ci")
            lines.append(
                f"  {titles[key]}: B's dominate C's {yes(cl['b_dominates_c'])} "
                f"(B share {100 * cl['b_share']:.1f} %, every B above every C: "
                f"{'yes' if cl['every_b_above_every_c'] else 'no'}); B1, B2 dominate "
                f"{yes(cl['b1_b2_dominate'])} (top two {', '.join(cl['top_two'])}; B1 rank "
                f"{cl['rank_of_b1']}, B2 rank {cl['rank_of_b2']}"
                + ("" if sep is None else f"; top two separated from the third by CIs: {sep}")
                + ")"
            )
    return "\n".join(lines)
