"""The experiment runner: `baxter-jax reproduce` (the study end to end) and `baxter-jax run FILE`.

:func:`run_experiment` runs the stages of an :class:`~baxter_jax.pipeline.experiment.Experiment` into one
results folder and can be interrupted and resumed (``--resume DIR``) without losing finished work:

1. ``references``: the nominal trajectory, the study's Table 5 optima and the nominal without the
   spring, evaluated in float64 (``references/*.json``);
2. ``optimize``: every preset x method x seed through :func:`baxter_jax.studies.optimization.optimize`, one
   folder each (``optimize/<preset>/<method>/seed<k>/``: config, history CSV, best point,
   checkpoint; an interrupted run resumes from its checkpoint); every optimum is re-evaluated in
   float64;
3. ``sensitivity``: exact-gradient DGSM and Sobol' indices per preset (``sensitivity/<preset>/``);
4. ``stepsize``: the finite-difference step-size study per preset (``stepsize/<preset>/``);
5. ``export``: coefficients (JSON) and a CSV of t, q, qd, qdd, tau at ``export.rate_hz`` for every
   optimum and reference (``trajectories/``);
6. ``experiment``: the study's experiment in MuJoCo simulation (``experiment/``);
7. ``identify``: which model explains the study's numbers: the identification by family, the
   results' sensitivity to the model and the headline results re-run in the identified models
   (``identify/``, docs/identification.md);
8. ``figures``: PNG plots of trajectories, torques, power, convergence and energies (``plots/``);
9. ``report``: ``report.md``, study vs ours, every number read from ``results.json``.

Independent stages run side by side, each in a process of its own
(:mod:`baxter_jax.pipeline.schedule`). ``results.json`` holds the effective config, the
provenance (versions, device, command), the wall time of every stage and of the run
(``total_wall_s``; ``part_wall_s`` per part), its XLA compilations and their time
(``compilations``, ``compile_s``,
persistent-cache ``cache_hits``, :mod:`baxter_jax.util.compilation`) and every number; it is
rewritten after each finished unit of work, and a resumed run skips what it records as done. ``config.toml`` is the effective config
(``baxter-jax run DIR/config.toml`` repeats the run).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from baxter_jax import params
from baxter_jax.pipeline import schedule
from baxter_jax.pipeline.experiment import Experiment, to_toml
from baxter_jax.studies.common import (
    check_memory,
    check_time_grid,
    evaluate_record,
    evaluator_for,
    feasible,
)
from baxter_jax.util.compilation import Compilations, count_compilations
from baxter_jax.util.info import run_info
from baxter_jax.util.io import (
    claim_results_dir,
    holds_run,
    read_run,
    write_json_atomic,
    write_text_atomic,
)
from baxter_jax.util.parallel import default_workers, run_grouped
from baxter_jax.util.progress import ProgressBar

__all__ = ["STAGES", "run_experiment"]

STAGES = schedule.STAGES  # the stages, in the order one after another runs them
REFERENCES = {
    "nominal": params.COEFFICIENT_SETS["nominal"],
    "paper-ga": params.COEFFICIENT_SETS["paper-ga"],
    "paper-gs": params.COEFFICIENT_SETS["paper-gs"],
}
METHOD_LABELS = {"ga": "GA", "cmaes": "CMA-ES", "multistart": "multistart"}


class _Run:
    """State of one experiment run: config, folder, evaluators, results and logging."""

    def __init__(self, experiment: Experiment, out: Path, results: dict, progress: bool) -> None:
        self.experiment, self.out, self.results, self.progress = experiment, out, results, progress
        self.evaluator = self._evaluator(experiment.numerics.dtype)
        self.evaluator64 = self._evaluator("float64")

    def _evaluator(self, dtype: str, spring: float | None = None):
        task = self.experiment.task
        return evaluator_for(
            backend=self.experiment.numerics.backend,
            dtype=dtype,
            t_final_s=task.t_final_s,
            n_samples=task.n_samples,
            spring_stiffness=task.spring_stiffness_N_m if spring is None else spring,
            energy_measure=task.energy_measure,
            start_deg=task.start_deg,
            end_deg=task.end_deg,
        )

    def log(self, text: str) -> None:
        if self.progress:
            print(text, file=sys.stderr, flush=True)

    def bar(self, label: str, total: int) -> ProgressBar | None:
        if not self.progress:
            return None
        return ProgressBar(label, total, unit=" runs" if total > 1 else "", stream=self.stream)

    stream = None  # progress bars' stream (None: stderr)
    clock: tuple[float, list[float]] | None = None  # this part's start, every part's wall time

    def save(self) -> None:
        if self.clock is not None:
            started, walls = self.clock
            walls[-1] = time.perf_counter() - started
            self.results["total_wall_s"] = sum(walls)
        write_json_atomic(self.out / "results.json", self.results)

    def record(self, B, C, name: str, evaluator=None) -> dict[str, Any]:
        return evaluate_record(evaluator or self.evaluator64, B, C, name)


class StageRun(_Run):
    """A stage's run in a process of its own (:mod:`baxter_jax.pipeline.schedule`): ``save``
    sends the stage's results to the calling process, the only writer of results.json."""

    def __init__(self, experiment, out, results, progress, *, save, stream) -> None:
        super().__init__(experiment, out, results, progress)
        self._send, self.stream = save, stream

    def save(self) -> None:
        self._send()


# ---- stages --------------------------------------------------------------------------------------


def _references(run: _Run) -> None:
    refs = {name: run.record(B, C, name) for name, (B, C) in REFERENCES.items()}
    refs["nominal-no-spring"] = run.record(
        *REFERENCES["nominal"], "nominal-no-spring", run._evaluator("float64", spring=0.0)
    )
    folder = run.out / "references"
    folder.mkdir(exist_ok=True)
    for name, rec in refs.items():
        write_json_atomic(folder / f"{name}.json", rec)
    run.results["references"] = refs
    run.log(
        "references: E_nominal = {:.4f} J, Table 5 GA {:.4f} J, GS {:.4f} J, no spring {:.4f} J "
        "(float64)".format(*(refs[k]["energy_J"] for k in (*REFERENCES, "nominal-no-spring")))
    )


def _pick_best(runs: list[dict[str, Any]], strict: bool) -> dict[str, Any]:
    """The best run: lowest float64 energy (among strict-feasible runs under 'strict', if any)."""
    pool = [r for r in runs if r["feasible_strict"]] if strict else []
    return min(pool or runs, key=lambda r: r["energy_J"])


def optimize_run(run: _Run, preset: str, method: str, seed: int, **folder: Any) -> dict[str, Any]:
    """One run of the optimize stage, with the experiment's budget, options and penalty weight
    (``folder``: ``out_dir=`` or ``resume_dir=``); benchmarks/optimize_runs.py times these."""
    from baxter_jax.studies.optimization import optimize

    return optimize(
        method, preset, seed, run.experiment.optimize.budget, progress=False,
        **_stage_settings(run, method), **folder,
    )  # fmt: skip


def _stage_settings(run: _Run, method: str) -> dict[str, Any]:
    """The optimize stage's options, evaluator and penalty weight of a method's runs."""
    cfg = run.experiment.optimize
    return {
        "options": dict(getattr(cfg, method)),
        "evaluator": run.evaluator,
        "penalty_weight_J": cfg.penalty_weight_J,
    }


def optimize_lanes_run(
    run: _Run, preset: str, method: str, seeds: list[int], out_dirs: list[Path]
) -> list[dict[str, Any]]:
    """Fresh runs of the optimize stage for several seeds as lanes of one program
    (:func:`baxter_jax.studies.optimization.optimize_lanes`), with the experiment's budget."""
    from baxter_jax.studies.optimization import optimize_lanes

    return optimize_lanes(
        method, preset, seeds, run.experiment.optimize.budget, out_dirs=out_dirs,
        **_stage_settings(run, method),
    )  # fmt: skip


# The methods whose seeds run as lanes where [optimize] lanes is on: the multistart's batched
# line searches under vmap run every lane until the slowest is done, so it gains nothing there.
LANE_METHODS = ("ga", "cmaes")


def _optimize(run: _Run) -> None:
    from baxter_jax.studies.optimization import program_group

    cfg = run.experiment.optimize
    units = [(p, m, s) for p in cfg.presets for m in cfg.methods for s in cfg.seeds]
    done = run.results.setdefault("optimize_runs", {})
    bar = run.bar("optimize", len(units))
    lock = threading.Lock()
    finished = [0]

    def key_of(unit: tuple[str, str, int]) -> str:
        preset, method, seed = unit
        return f"{preset}/{method}/seed{seed}"

    def show(key: str) -> None:  # under the lock
        finished[0] += 1
        if bar is not None:
            r = done[key]
            bar.update(finished[0], f"{key}: {r['energy_J']:.4f} J in {r['wall_s']:.1f} s")

    def folder_of(unit: tuple[str, str, int]) -> Path:
        preset, method, seed = unit
        return run.out / "optimize" / preset / method / f"seed{seed}"

    def one(batch: tuple[tuple[str, str, int], ...]) -> None:
        preset, method, seed = batch[0]
        if len(batch) > 1:  # fresh runs, seeds as lanes
            seeds = [u[2] for u in batch]
            bests = optimize_lanes_run(run, preset, method, seeds, [folder_of(u) for u in batch])
        else:
            folder = folder_of(batch[0])
            kwargs = (
                {"resume_dir": folder} if holds_run(folder, "optimize") else {"out_dir": folder}
            )
            bests = [optimize_run(run, preset, method, seed, **kwargs)]
        for unit, best in zip(batch, bests, strict=True):
            finish(unit, best, len(batch))

    def finish(unit: tuple[str, str, int], best: dict[str, Any], lanes: int) -> None:
        preset, method, seed = unit
        key, folder = key_of(unit), folder_of(unit)
        rec = run.record(best["B"], best["C"], key)
        with lock:
            done[key] = {
                "preset": preset,
                "method": method,
                "seed": seed,
                "energy_J": rec["energy_J"],
                "energy_run_dtype_J": best["best_energy_J"],
                "objective_J": best["objective_J"],
                "B": best["B"],
                "C": best["C"],
                "feasible_strict": feasible(rec),
                "evaluations": best["evaluations"],
                "gradient_evaluations": best["gradient_evaluations"],
                "wall_s": best["wall_s"],
                "reason": best["reason"],
                "distinct_minima": len(best.get("minima", [])) or None,
                "lanes": lanes,
                "report": rec,
                "folder": str(folder.relative_to(run.out)),
            }
            run.save()
            show(key)

    for unit in units:
        if key_of(unit) in done:
            show(key_of(unit))
    todo = [u for u in units if key_of(u) not in done]
    # Fresh runs of one preset and method go as lanes of one program where lanes are on; a run
    # with a folder already (an interrupted one) resumes alone.
    lanes = cfg.lanes
    batches: dict[tuple[str, ...], list[tuple[str, str, int]]] = {}
    for u in todo:
        laned = lanes and u[1] in LANE_METHODS and not holds_run(folder_of(u), "optimize")
        batches.setdefault(u[:2] if laned else u, []).append(u)
    items = [tuple(b) for b in batches.values()]
    # Runs that share compiled programs run one after another; the others side by side.
    groups = {
        b: program_group(b[0][1], b[0][0], run.evaluator, cfg.penalty_weight_J) for b in items
    }
    run_grouped(items, groups.__getitem__, one)
    ordered = {key_of(u): done[key_of(u)] for u in units}  # the config's order, as one at a time
    done.clear()
    done.update(ordered)
    if bar is not None:
        bar.close()
    # the references stage may run beside this one: the same float64 record of the nominal
    nominal = run.results.get("references", {}).get("nominal") or run.record(
        *REFERENCES["nominal"], "nominal"
    )
    summary: dict[str, Any] = {}
    for preset in cfg.presets:
        per_method = {}
        for method in cfg.methods:
            runs = [done[f"{preset}/{method}/seed{s}"] for s in cfg.seeds]
            best = _pick_best(runs, preset == "strict")
            per_method[method] = {
                "best_seed": best["seed"],
                "energy_J": best["energy_J"],
                "feasible_strict": best["feasible_strict"],
                "B": best["B"],
                "C": best["C"],
                "seed_energies_J": [r["energy_J"] for r in runs],
                "evaluations_mean": float(np.mean([r["evaluations"] for r in runs])),
                "gradient_evaluations_mean": float(
                    np.mean([r["gradient_evaluations"] for r in runs])
                ),
                "wall_s_mean": float(np.mean([r["wall_s"] for r in runs])),
                "saving_vs_nominal_percent": 100.0 * (1 - best["energy_J"] / nominal["energy_J"]),
            }
        energies = [v["energy_J"] for v in per_method.values()]
        overall = min(per_method, key=lambda m: per_method[m]["energy_J"])
        summary[preset] = {
            "methods": per_method,
            "best_method": overall,
            "best_energy_J": per_method[overall]["energy_J"],
            "spread_percent": 100.0 * (max(energies) - min(energies)) / min(energies),
        }
        run.log(
            f"optimize {preset}: "
            + ", ".join(f"{METHOD_LABELS[m]} {v['energy_J']:.4f} J" for m, v in per_method.items())
            + f" (best of {len(cfg.seeds)} seeds; spread {summary[preset]['spread_percent']:.3f} %)"
        )
    run.results["optimize"] = summary


def _sensitivity(run: _Run) -> None:
    from baxter_jax.studies import sensitivity as sc

    cfg = run.experiment.sensitivity
    done = run.results.setdefault("sensitivity", {})
    units = [(p, m) for p in cfg.presets for m in ("gradient", "sobol")]
    bar = run.bar("sensitivity", len(units))
    for i, (preset, method) in enumerate(units):
        key = f"{preset}/{method}"
        if key not in done:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="coefficients outside the study's bounds")
                result, rec = sc.run_sensitivity(
                    "energy",
                    method,
                    cfg.gradient_samples if method == "gradient" else cfg.sobol_samples,
                    preset=preset,
                    sampling=cfg.sampling,
                    seed=cfg.seed,
                    n_bootstrap=cfg.n_bootstrap,
                    evaluator=run.evaluator,
                )
            folder = run.out / "sensitivity" / preset / method
            sc.write_outputs(
                folder, rec, result, {"sensitivity": dataclasses.asdict(cfg), **run_info()}
            )
            measures = (
                ("first_order", "total")
                if method == "sobol"
                else ("raw_mean_abs", "scaled_mean_abs")
            )
            done[key] = {
                "preset": preset,
                "method": method,
                "n_evaluations": rec["n_evaluations"],
                "wall_s": rec["wall_s"],
                "rankings": {m: rec["rankings"][m] for m in measures},
                "claims": {m: rec["claims"][m] for m in measures},
                "values": {
                    m: np.asarray(
                        getattr(result, m)
                        if method == "sobol"
                        else getattr(result, m.removesuffix("_mean_abs")).mean_abs
                    ).tolist()
                    for m in measures
                },
                "folder": str(folder.relative_to(run.out)),
            }
            run.save()
        if bar is not None:
            top = done[key]["rankings"][next(iter(done[key]["rankings"]))][:3]
            bar.update(i + 1, f"{key}: top {', '.join(top)}")
    if bar is not None:
        bar.close()
    for preset in cfg.presets:
        s = done[f"{preset}/sobol"]
        run.log(
            f"sensitivity {preset}: total Sobol' ranking {', '.join(s['rankings']['total'][:4])}; "
            f"|dE/dx| (scaled) ranking {', '.join(done[f'{preset}/gradient']['rankings']['scaled_mean_abs'][:4])}"
        )


def _stepsize(run: _Run) -> None:
    from baxter_jax.studies import stepsize as st

    cfg = run.experiment.stepsize
    done = run.results.setdefault("stepsize", {})
    todo = [p for p in cfg.presets if p not in done]
    config = st.stepsize_config(cfg.n_starts, cfg.max_iterations, dict(cfg.options))
    compiled = st.compile_solvers(todo, run.evaluator64, config, cfg.seed) if todo else {}
    bar = run.bar("stepsize", len(cfg.presets))
    for i, preset in enumerate(cfg.presets):
        if preset not in done:
            rec = st.stepsize_study(
                cfg.steps,
                preset=preset,
                seed=cfg.seed,
                n_starts=cfg.n_starts,
                max_iterations=cfg.max_iterations,
                evaluator=run.evaluator64,
                options=dict(cfg.options),
                compile_s=compiled[preset],
            )
            folder = run.out / "stepsize" / preset
            st.write_outputs(
                str(folder),
                rec,
                {"stepsize": dataclasses.asdict(cfg), "model": rec["model"], **run_info()},
            )
            done[preset] = {
                "rows": rec["rows"],
                "summary": rec["summary"],
                "text": rec["text"],
                "wall_s": rec["wall_s"],
                "compile_s": rec["compile_s"],
                "folder": str(folder.relative_to(run.out)),
            }
            run.save()
        if bar is not None:
            bar.update(i + 1, f"{preset}: {done[preset]['wall_s']:.1f} s")
    if bar is not None:
        bar.close()
    for preset in cfg.presets:
        s = done[preset]["summary"]
        if "iterations_change_percent_largest_vs_smallest" in s:
            run.log(
                f"stepsize {preset}: h={s['largest_step']:g} vs {s['smallest_step']:g}: iterations "
                f"{s['iterations_change_percent_largest_vs_smallest']:+.1f} %, optimum "
                f"{s['energy_change_percent_largest_vs_smallest']:+.2e} %"
            )


def _optima(run: _Run) -> dict[str, tuple[str, list[float], list[float]]]:
    """Every trajectory worth exporting: name -> (label, B, C)."""
    out = {name: (name, list(B), list(C)) for name, (B, C) in REFERENCES.items()}
    for preset, s in run.results.get("optimize", {}).items():
        for method, m in s["methods"].items():
            out[f"{preset}-{method}"] = (
                f"{preset}: {METHOD_LABELS[method]} (seed {m['best_seed']})",
                m["B"],
                m["C"],
            )
    return out


def _export(run: _Run) -> None:
    from baxter_jax.studies.export import export_trajectory

    folder = run.out / "trajectories"
    folder.mkdir(exist_ok=True)
    exported = {}
    for name, (label, B, C) in _optima(run).items():
        export_trajectory(
            run.evaluator64, B, C, folder / name, rate_hz=run.experiment.export.rate_hz, label=label
        )
        exported[name] = {"json": f"trajectories/{name}.json", "csv": f"trajectories/{name}.csv"}
    run.results["trajectories"] = exported
    run.log(
        f"export: {len(exported)} trajectories at {run.experiment.export.rate_hz:g} Hz in {folder}"
    )


def _experiment(run: _Run) -> None:
    """The study's experiment in simulation: the references and each preset's best optimum."""
    from baxter_jax.energy import Task
    from baxter_jax.pipeline import sim_figures

    cfg, task = run.experiment.simulation, run.experiment.task
    sets = {
        f"ours {preset} ({METHOD_LABELS[s['best_method']]})": (
            s["methods"][s["best_method"]]["B"],
            s["methods"][s["best_method"]]["C"],
        )
        for preset, s in run.results.get("optimize", {}).items()
    }
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="coefficients outside the study's bounds")
        record = sim_figures.experiment_stage(
            run.out / "experiment",
            sets,
            controllers=cfg.controllers,
            dt=cfg.dt_s,
            clearances_m=cfg.clearances_m,
            task=Task(task.start_deg, task.end_deg, task.t_final_s, task.n_samples),
            with_fit=cfg.fit_nominal,
        )
    run.results["experiment"] = {**record, "folder": "experiment"}
    ctrl = record["default_controller"]
    run.log(
        "experiment: measured energy under "
        + ctrl
        + ": "
        + ", ".join(f"{n} {r[ctrl]['measured_energy_J']:.4f} J" for n, r in record["runs"].items())
    )


def _identify_not_applicable(experiment: Experiment) -> str | None:
    """Why the identification does not apply to this experiment's task (None: it applies)."""
    task = experiment.task
    if (
        tuple(task.start_deg) != params.START_DEG
        or tuple(task.end_deg) != params.END_DEG
        or task.t_final_s != params.T_FINAL_S
    ):
        return "the task is not the study's move (the identification fits the study's energies)"
    if task.spring_stiffness_N_m != params.SPRING_STIFFNESS_N_M or task.energy_measure != "abs":
        return "the task's spring or energy measure is not the study's (ours is the default model)"
    return None


def _identify(run: _Run) -> None:
    """Which model explains the study's numbers (studies/identify.py), on the task's grid."""
    from baxter_jax.studies import identify

    cfg = run.experiment.identify
    reason = _identify_not_applicable(run.experiment)
    if reason is not None:
        run.results["identify"] = {"not_applicable": reason}
        run.log(f"identify: skipped: {reason}")
        return
    opt = run.experiment.optimize
    study = identify.identification_study(
        cfg.families,
        n_samples=run.experiment.task.n_samples,
        n_starts=cfg.n_starts,
        n_iterations=cfg.n_iterations,
        seed=cfg.seed,
        weights=identify.Weights(stationarity=cfg.stationarity_weight, s0=cfg.s0_weight),
        sobol_n=cfg.sobol_n,
        headline=cfg.headline,
        headline_budget=opt.budget,
        headline_options=dict(opt.cmaes),
        headline_dtype=run.experiment.numerics.dtype,
        headline_presets=cfg.headline_presets,
        headline_sobol_n=cfg.headline_sobol_n,
        log=run.log,
    )
    folder = run.out / "identify"
    folder.mkdir(exist_ok=True)
    files = identify.write_identification(folder, study, run.results["provenance"])
    run.results["identify"] = {**study, "folder": "identify", "files": files}
    fits = [r["family"] for r in study["identified"] if r["plausible"]]
    run.log(
        "identify: "
        + (f"plausible: {', '.join(fits)}" if fits else "no family gives a plausible model")
    )


def _figures(run: _Run) -> None:
    from baxter_jax.pipeline import figures

    plots = run.out / "plots"
    made: dict[str, str] = {}
    nominal = REFERENCES["nominal"]
    for preset, s in run.results.get("optimize", {}).items():
        best = s["methods"][s["best_method"]]
        sets = {
            "nominal": nominal,
            "study Table 5 (GA)": REFERENCES["paper-ga"],
            f"ours, {METHOD_LABELS[s['best_method']]}": (best["B"], best["C"]),
        }
        for kind, fn in (
            ("trajectories", figures.plot_trajectories),
            ("torques", figures.plot_torques),
            ("power", figures.plot_power),
        ):
            made[f"{kind}-{preset}"] = str(
                fn(run.evaluator64, sets, plots / f"{kind}-{preset}.png")
            )
        histories = {
            f"{METHOD_LABELS[r['method']]} seed {r['seed']}": run.out / r["folder"] / "history.csv"
            for r in run.results["optimize_runs"].values()
            if r["preset"] == preset
        }
        refs = run.results["references"]
        made[f"convergence-{preset}"] = str(
            figures.plot_convergence(
                histories,
                plots / f"convergence-{preset}.png",
                reference_lines={
                    "nominal": refs["nominal"]["energy_J"],
                    "Table 5 GA in our model": refs["paper-ga"]["energy_J"],
                },
            )
        )
    if run.results.get("optimize"):
        values = {
            "study: nominal": params.STUDY_NOMINAL_ENERGY_J,
            "study: GA optimum": params.STUDY_GA_ENERGY_J,
            "study: GlobalSearch optimum": params.STUDY_GS_ENERGY_J,
            "ours: nominal": run.results["references"]["nominal"]["energy_J"],
            "ours: Table 5 GA": run.results["references"]["paper-ga"]["energy_J"],
            "ours: Table 5 GS": run.results["references"]["paper-gs"]["energy_J"],
        }
        for preset, s in run.results["optimize"].items():
            for method, m in s["methods"].items():
                values[f"ours: {preset} {METHOD_LABELS[method]}"] = m["energy_J"]
        made["energies"] = str(
            figures.plot_energy_bars(values, plots / "energies.png", title="Energy of the move (J)")
        )
    run.results["plots"] = {k: str(Path(v).relative_to(run.out)) for k, v in made.items()}
    run.log(f"figures: {len(made)} plots in {plots}")


def _report(run: _Run) -> None:
    from baxter_jax.pipeline.report import write_report

    path = write_report(run.results, run.out / "report.md")
    run.log(f"report: {path}")


STAGE_FUNCTIONS = {
    "references": _references,
    "optimize": _optimize,
    "sensitivity": _sensitivity,
    "stepsize": _stepsize,
    "export": _export,
    "experiment": _experiment,
    "identify": _identify,
    "figures": _figures,
    "report": _report,
}


def _skipped(experiment: Experiment, stage: str) -> bool:
    if stage == "experiment":
        return not experiment.simulation.run
    if stage == "identify":
        return not experiment.identify.run
    return (
        stage in ("optimize", "sensitivity", "stepsize") and not getattr(experiment, stage).presets
    )


def _differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: stored {a!r}, now {b!r}")
    return out


def run_experiment(
    experiment: Experiment,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or, with ``resume``, continue) every stage of an experiment; returns results.json's data.

    Needs 64-bit JAX (``jax_enable_x64``): the references, the re-evaluation of every optimum and
    the step-size study are float64; the optimizations and sensitivities run in
    ``experiment.numerics.dtype``.

    Independent stages run side by side in spawned processes (:mod:`baxter_jax.pipeline.schedule`;
    ``BAXTER_JAX_WORKERS=1``: one after another in this process), so a script that calls this
    must guard its entry point (``if __name__ == "__main__":``), as any script that starts
    processes with ``multiprocessing``'s spawn does.
    """
    import jax

    if not jax.config.jax_enable_x64:
        raise ValueError("run_experiment needs jax_enable_x64 on (the CLI turns it on)")
    out = Path(out_dir)
    config = json.loads(json.dumps(experiment.to_dict()))
    # Everything checkable is checked before the folder is claimed: the config validated itself
    # when it was built (every table, stage options included), the time grid here.
    task = experiment.task
    check_memory(experiment.numerics.backend, task.n_samples, gradient=True)
    check_time_grid(
        evaluator_for(
            backend=experiment.numerics.backend,
            dtype="float64",
            t_final_s=task.t_final_s,
            n_samples=task.n_samples,
            spring_stiffness=task.spring_stiffness_N_m,
            energy_measure=task.energy_measure,
            start_deg=task.start_deg,
            end_deg=task.end_deg,
        )
    )
    claim = claim_results_dir(out, "experiment", resume=resume)
    try:
        if resume:
            results = read_run(out, "experiment")
            _check_resumable(out, results, config)
            results["config"] = config
            results.setdefault("stages", {})
            results.setdefault("parts", [])
        else:
            results = {"config": config, "stages": {}, "parts": []}
        return _run_stages(experiment, out, results, progress)
    finally:
        claim.release()


# The stages whose work depends on each table of the config (top-level keys: every stage).
_TABLE_STAGES = {
    "optimize": ("optimize",),
    "sensitivity": ("sensitivity",),
    "stepsize": ("stepsize",),
    "export": ("export",),
    "identify": ("identify",),
    "description": ("report",),
}
# What a stage's partial work leaves in results.json before the stage is done.
_PARTIAL = {"optimize": "optimize_runs", "sensitivity": "sensitivity", "stepsize": "stepsize"}


def _started(results: dict[str, Any], stage: str) -> bool:
    return stage in results.get("stages", {}) or bool(results.get(_PARTIAL.get(stage, ""), None))


def _check_resumable(out: Path, results: dict[str, Any], config: dict[str, Any]) -> None:
    """Refuse a changed config unless every change is in a table whose stages have not started."""
    stored = results["config"]
    if not isinstance(results.get("stages", {}), dict):
        raise ValueError(  # noqa: TRY004 (a corrupt file: the CLI reports ValueErrors)
            f"{out / 'results.json'} is corrupt: its 'stages' is not a JSON object"
        )
    blocking = []
    for key in sorted(set(stored) | set(config)):
        diff = _differences({key: stored.get(key)}, {key: config.get(key)})
        if diff and any(_started(results, st) for st in _TABLE_STAGES.get(key, STAGES)):
            blocking += diff
    if blocking:
        raise ValueError(
            f"cannot resume {out}: it is a different experiment ({'; '.join(blocking)}); only "
            "tables of stages not yet started may change"
        )


def _run_stages(
    experiment: Experiment, out: Path, results: dict[str, Any], progress: bool
) -> dict[str, Any]:
    """Run the stages not yet done into the claimed folder ``out``."""
    results["parts"].append(run_info())
    results["provenance"] = results["parts"][0]
    run = _Run(experiment, out, results, progress)
    start = time.perf_counter()
    # the wall time of each part (a resume is another): stages side by side do not add up
    earlier = [sum(s.get("wall_s", 0.0) for s in results["stages"].values())]
    walls = results.setdefault("part_wall_s", earlier if results["stages"] else [])
    walls.append(0.0)
    run.clock = (start, walls)
    run.save()  # first: a folder holding results.json is resumable, whatever a kill left out
    write_text_atomic(out / "config.toml", to_toml(experiment))

    def numbered(stage: str) -> str:
        return f"[{STAGES.index(stage) + 1}/{len(STAGES)}] {stage}"

    todo = [s for s in STAGES if not _skipped(experiment, s)]
    for stage in todo:
        state = results["stages"].get(stage, {})
        if state.get("status") == "done":
            run.log(f"{numbered(stage)}: done earlier ({state['wall_s']:.1f} s), skipped")
    todo = [s for s in todo if results["stages"].get(s, {}).get("status") != "done"]

    def finished(stage: str, wall_s: float, counts: dict[str, Any], notes: list[str]) -> None:
        for note in notes:
            run.log(f"  note: {note}")
        state = results["stages"].get(stage, {})
        run.log(f"  {stage}: {wall_s:.1f} s, {Compilations.from_dict(counts).summary()}")
        results["stages"][stage] = {
            "status": "done",
            "wall_s": state.get("wall_s", 0.0) + wall_s,
            **_add_counts(state, counts),
            **({"notes": notes} if notes else {}),
        }
        results["stages"] = {k: results["stages"][k] for k in STAGES if k in results["stages"]}
        run.save()

    def inline(stage: str) -> None:
        run.log(numbered(stage))
        finished(stage, *run_stage(run, stage))

    workers = default_workers()
    if workers <= 1 or len(todo) <= 1:
        for stage in todo:
            inline(stage)
    else:  # everything below runs in this thread: the stage processes only send messages

        def merged(stage: str, data: dict[str, Any]) -> None:
            results.update(data)
            run.save()

        def done(stage, data, wall_s, counts, notes) -> None:
            results.update(data)
            finished(stage, wall_s, counts, notes)

        schedule.run_side_by_side(
            todo,
            workers=workers,
            run_inline=inline,
            start_args=lambda stage: (experiment, str(out), results, progress),
            on_save=merged,
            on_done=done,
            on_start=lambda stage: run.log(f"{numbered(stage)} (in a process of its own)"),
        )
    run.log(
        f"finished in {time.perf_counter() - start:.1f} s "
        f"(all parts: {results['total_wall_s']:.1f} s); report: {out / 'report.md'}"
    )
    return results


def run_stage(run: _Run, stage: str) -> tuple[float, dict[str, Any], list[str]]:
    """Run one stage: its wall time, its compilations (:meth:`Compilations.as_dict`) and notes."""
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught, count_compilations() as compiled:
        warnings.simplefilter("always")
        STAGE_FUNCTIONS[stage](run)
    return time.perf_counter() - t0, compiled.as_dict(), _stage_notes(caught)


def _add_counts(state: dict[str, Any], counts: dict[str, Any]) -> dict[str, Any]:
    """A stage's compile counts and times, added to those of its earlier parts (a resume)."""
    return {k: type(v)(state.get(k, 0)) + v for k, v in counts.items()}


def _stage_notes(caught: list[warnings.WarningMessage]) -> list[str]:
    """A stage's warnings, each distinct one once: the bounds notes merged into one line."""
    bounds, notes = [], []
    prefix = "coefficients outside the study's bounds (Eqs. 11-15): "
    for w in caught:
        text = str(w.message)
        if text.startswith(prefix):
            bounds += [v for v in text.removeprefix(prefix).split("; ") if v not in bounds]
        elif text not in notes:
            notes.append(text)
    return ([prefix + "; ".join(bounds)] if bounds else []) + notes
