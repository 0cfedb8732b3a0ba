"""The experiment runner for one optimization, and the `baxter-jax optimize` command.

``optimize(method, preset, seed, budget)`` builds the energy problem of a preset
(:func:`baxter_jax.problem.make_problem`), drives :func:`baxter_jax.optim.run` for ``ga``,
``cmaes`` or ``multistart`` with a progress bar on stderr, checkpoints the optimizer state, and
writes to its folder:

- ``config.json``: the run's identity (method, preset, seed, budget, effective optimizer config,
  model/numerics settings, penalty weight), which a resume must match, and the provenance
  (versions, device, command) of every part of the run;
- ``history.csv``: ``step, best_energy_J, mean_energy_J, evaluations, gradient_evaluations,
  wall_s`` per generation (GA, CMA-ES) or per block of ``iterations_per_step`` iterations
  (multistart); under ``strict`` the energies are the penalized objective, which equals the
  energy at feasible points; ``mean`` is over the population / the local-search lanes;
- ``best.json``: the best point (B, C), its energy, the full ``evaluate --json`` report,
  ``feasible_strict``, evaluations, wall time and the reference energies (nominal, Table 5);
- ``minima.json`` (multistart): the distinct local minima, best first;
- ``checkpoint/checkpoint.npz``: one file with the optimizer state, history and the wall time
  spent so far (saved at the end of a block once ``checkpoint_seconds`` have passed since the
  last save, every ``checkpoint_every`` steps if given, and at the end, so a kill leaves a
  consistent checkpoint); ``resume_dir`` continues from it, bit-identically to
  an uninterrupted run with the same seed (``wall_s`` adds up the parts).

Budgets. Defaults (``budget=None``): GA with the study's settings (population 200 in 4
sub-populations, 140 generations, migration every 20: 200 x 141 = 28 200 evaluations with the
initial population); CMA-ES with lambda = 64 for 440 generations (28 160 evaluations);
multistart with 1 024 trial points, 32 local searches of at most 200 iterations with the
Lewis-Overton Wolfe line search (about 2 300 evaluations and 1 300 gradients under ``paper``;
it usually converges earlier). On a problem with a relaxation (``strict`` once
:func:`~baxter_jax.problem.make_problem` gives it the energy alone on the same box), CMA-ES
spends at most 40 % of its generations and the multistart at most half of its iterations on
the relaxation first and then restart on the problem from its solution (about 7 700
evaluations and 4 100 gradients for the multistart); see :mod:`baxter_jax.optim.cmaes` and
:mod:`baxter_jax.optim.multistart`. ``budget=N`` is a cap on evaluations
(a gradient counts as one evaluation): it sets the GA's and CMA-ES's ``max_generations`` to the
most generations that fit in N (unless ``max_generations`` is given in ``options``; the GA's
mutation schedule then ends at the budget) and stops a run after the first step at which the
count reaches N (GA and CMA-ES never exceed N; multistart may exceed it by one step).
``max_steps`` only stops the run early, as a kill would, without changing the algorithm: resume
the folder later to finish it.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from collections.abc import Hashable, Sequence
from typing import Any

import jax
import numpy as np

from baxter_jax import params
from baxter_jax.choices import DEFAULT_BLOCK_STEPS, DEFAULT_CHECKPOINT_SECONDS
from baxter_jax.energy import Evaluator, validate_coefficients
from baxter_jax.optim import base, cmaes, ga, multistart
from baxter_jax.problem import PRESETS, VARIABLE_NAMES, Formulation, check_box, make_problem
from baxter_jax.studies.common import (
    REFERENCE_SETS,
    check_time_grid,
    evaluate_record,
    evaluate_rows,
    evaluator_for,
    feasible,
)
from baxter_jax.studies.export import export_trajectory
from baxter_jax.util.info import run_info
from baxter_jax.util.io import claim_results_dir, read_run, write_json_atomic, write_text_atomic
from baxter_jax.util.progress import ProgressBar

__all__ = [
    "DEFAULT_BLOCK_STEPS",
    "DEFAULT_OPTIONS",
    "METHODS",
    "optimize",
    "optimizer_config",
    "program_group",
]

METHODS = {"ga": ga, "cmaes": cmaes, "multistart": multistart}
# Runner defaults on top of each module's Config defaults (the GA's are the study's settings).
# CMA-ES and the multistart solve a problem's relaxation first (strict: the energy without its
# penalty, whose feasible optimum has a narrow basin); the multistart's Wolfe line search lets
# BFGS cross the penalty's kinks. CMA-ES projects onto the box (bound_handling='clip'): the optima sit
# on many bounds at once (paper: 12 of 14), whose basins the smooth box transformation makes
# small; measured on the 2-core CPU, seeds 0-2, paper: 27.3737 J in all three with 'clip' against
# 27.97 / 27.90 / 27.37 J with 'transform' (the GA: 27.372 J); paper-t5 28.2169 J in all three.
DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "ga": {},
    "cmaes": {
        "population_size": 64,
        "max_generations": 440,
        "function_tolerance": 1e-6,
        "step_tolerance": 1e-6,
        "relaxed_fraction": 0.4,
        "bound_handling": "clip",
    },
    "multistart": {
        "n_starts": 32,
        "n_sobol": 512,
        "n_uniform": 512,
        "max_iterations": 200,
        "iterations_per_step": 5,
        "line_search": "wolfe",
        "relaxed_fraction": 0.5,
    },
}
CHECKPOINT = "checkpoint"
HISTORY_COLUMNS = (
    "step",
    "best_energy_J",
    "mean_energy_J",
    "evaluations",
    "gradient_evaluations",
    "wall_s",
)


_PROBLEMS: dict[tuple[int, Formulation], tuple[Evaluator, base.BoxProblem]] = {}


def _problem(
    evaluator: Evaluator, formulation: Formulation, box: tuple[Any, Any] | None = None
) -> base.BoxProblem:
    """One problem per (evaluator, formulation, box): jitted optimizer steps are cached per
    problem."""
    key = (id(evaluator), formulation, None if box is None else tuple(map(tuple, box)))
    if key not in _PROBLEMS:
        _PROBLEMS[key] = (evaluator, make_problem(formulation, evaluator, box=box))
    return _PROBLEMS[key][1]


def program_group(
    method: str,
    preset: str,
    evaluator: Evaluator,
    penalty_weight_J: float | None = None,
    box: tuple[Any, Any] | None = None,
) -> Hashable:
    """Equal for :func:`optimize` runs that use the same compiled programs (the box and the seed
    are inputs of them): :func:`baxter_jax.util.parallel.run_grouped` runs these one after another."""
    formulation = (
        Formulation(preset)
        if penalty_weight_J is None
        else Formulation(preset, penalty_weight_J=penalty_weight_J)
    )
    return (method, base.program_key(_problem(evaluator, formulation, box)))


def _study_move(task: Any) -> bool:
    """Whether a task is the study's move (start, end, t_f), where Table 4/5 are references."""
    return (
        tuple(task.start_deg) == params.START_DEG
        and tuple(task.end_deg) == params.END_DEG
        and task.t_final_s == params.T_FINAL_S
    )


def _task_record(task: Any) -> dict[str, Any]:
    return {
        "start_deg": list(task.start_deg),
        "end_deg": list(task.end_deg),
        "t_final_s": task.t_final_s,
    }


def _json_normal(obj: Any) -> Any:
    """obj as it reads back from JSON (tuples -> lists), for comparisons with a stored config."""
    return json.loads(json.dumps(obj))


def _write_history(path: str, history: dict[str, Any]) -> None:
    keys = ("step", "best_f", "mean_f", "n_fev", "n_gev", "wall_s")
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(HISTORY_COLUMNS)
    for row in zip(*(history[k] for k in keys)):
        writer.writerow([repr(v) if isinstance(v, float) else v for v in row])
    write_text_atomic(path, buffer.getvalue())


def optimizer_config(method: str, budget: int | None, options: dict[str, Any]) -> Any:
    """The effective Config: runner defaults, then ``options``, then the budget's generations."""
    module = METHODS[method]
    merged = {**DEFAULT_OPTIONS[method], **module.Config.resolve_aliases(options)}
    config = module.Config.from_dict(merged)
    if budget is None:
        return config
    if method == "ga":
        need = 2 * config.population_size
        if budget < need:
            raise ValueError(
                f"budget {budget} is too small for the GA: the initial population and one "
                f"generation take {need} evaluations (population_size {config.population_size})"
            )
        if "max_generations" not in options:
            config = dataclasses.replace(
                config, max_generations=budget // config.population_size - 1
            )
    elif method == "cmaes":
        lam = cmaes.constants(len(VARIABLE_NAMES), config).lam
        if budget < lam:
            raise ValueError(
                f"budget {budget} is too small for CMA-ES: one generation takes {lam} evaluations"
            )
        if "max_generations" not in options:
            config = dataclasses.replace(config, max_generations=budget // lam)
    else:
        n_trial = config.n_sobol + config.n_uniform + (config.x0 is not None)
        if budget <= n_trial:
            raise ValueError(
                f"budget {budget} is too small for the multistart: its {n_trial} trial points "
                f"alone take {n_trial} evaluations"
            )
    return config


def _total_steps(method: str, config: Any) -> int:
    if method == "multistart":
        return -(-config.max_iterations // config.iterations_per_step)
    return config.max_generations


def _saving_percent(energy_J: float, reference_J: float) -> float | None:
    """100 (1 - E / E_ref), or None where it is no number (a zero or non-finite reference)."""
    if not (math.isfinite(reference_J) and reference_J > 0 and math.isfinite(energy_J)):
        return None
    return 100.0 * (1.0 - energy_J / reference_J)


def _check_int(name: str, value: Any, low: int, high: int | None = None) -> None:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok or value < low or (high is not None and value > high):
        allowed = f"[{low}, {high}]" if high is not None else f">= {low}"
        raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")


def optimize(
    method: str,
    preset: str = "paper",
    seed: int = 0,
    budget: int | None = None,
    *,
    options: dict[str, Any] | None = None,
    evaluator: Evaluator | None = None,
    box: tuple[Any, Any] | None = None,
    reference: tuple[Any, Any] | None = None,
    penalty_weight_J: float | None = None,
    max_steps: int | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    resume_dir: str | os.PathLike[str] | None = None,
    checkpoint_every: int = 0,
    checkpoint_seconds: float | None = DEFAULT_CHECKPOINT_SECONDS,
    block_steps: int = DEFAULT_BLOCK_STEPS,
    progress: bool = True,
) -> dict[str, Any]:
    """Run one optimization of the energy problem; returns the ``best.json`` record.

    Args:
        method: 'ga', 'cmaes' or 'multistart'.
        preset: 'paper', 'paper-t5' or 'strict' (see :mod:`baxter_jax.problem`).
        seed: PRNG seed, integer in [0, 2**32 - 1]; the run is deterministic given it.
        budget: cap on evaluations (gradients count as evaluations), or None for the method's
            default budget (module docstring).
        options: overrides of the method's Config fields (e.g. ``{"population_size": 40}``).
        evaluator: model, task (the move) and numerics; default :func:`evaluator_for` ()
            (the study's move, 1201 samples).
        box: (lower, upper) of x = (B, C), each (14,), instead of the preset's box.
        reference: (B, C) of a trajectory of this move to report the saving against. The
            study's nominal and Table 5 sets are references only on the study's own move;
            on another move without ``reference`` no saving is reported.
        penalty_weight_J: strict penalty weight (default :data:`problem.PENALTY_WEIGHT_J`).
        max_steps: stop after this many steps in total (as a kill would); resume to finish.
        out_dir: results folder (created; must not already hold a run).
        resume_dir: a folder written by an earlier, interrupted (or finished) run with the same
            configuration: continue it there.
        checkpoint_every: also save the optimizer state every this many steps (0: by time only).
        checkpoint_seconds: save at the end of a block once this many seconds have passed since
            the last save (None: only by ``checkpoint_every`` and at the end).
        block_steps: steps per dispatch to the device (:func:`baxter_jax.optim.run`; a block
            also ends at each checkpoint); the results do not depend on it.
        progress: show the progress bar on stderr (updated at the end of each block).

    Returns:
        dict with best_energy_J, B, C, evaluations, gradient_evaluations, wall_s,
        feasible_strict, report (the `evaluate --json` fields), references_J,
        saving_percent (vs the reference or the nominal, None without one), ... (and minima
        for multistart). With ``out_dir``, the best trajectory is also written at 100 Hz as
        ``trajectory.csv`` / ``trajectory.json`` (:func:`~baxter_jax.studies.export.export_trajectory`).
    """
    t_start = time.perf_counter()
    run = _prepare(
        method, preset, seed, budget, options, evaluator, box, reference, penalty_weight_J,
        max_steps, checkpoint_every, checkpoint_seconds, block_steps,
    )  # fmt: skip
    claim = None
    if resume_dir is not None:
        resume_dir = os.fspath(resume_dir)
        if out_dir is not None and os.path.abspath(os.fspath(out_dir)) != os.path.abspath(
            resume_dir
        ):
            raise ValueError(f"--out {out_dir} and --resume {resume_dir} must be the same folder")
        stored = read_run(resume_dir, "optimize")
        _check_same_run(resume_dir, stored, run.identity)
        out_dir = resume_dir
    if out_dir is not None:
        out_dir = os.fspath(out_dir)
        claim = claim_results_dir(out_dir, "optimize", resume=resume_dir is not None)
        if resume_dir is None:
            stored = {"run": run.identity, "parts": []}
    try:
        run = dataclasses.replace(
            run, out_dir=out_dir, stored=stored if out_dir is not None else None
        )
        start = _start(run, resuming=resume_dir is not None)
        bar = ProgressBar(start.label, start.total) if progress else None

        def callback(step: int, state: Any, record: dict[str, float]) -> bool:
            if bar is not None:
                bar.update(step, f"best {record['best_f']:.6f} J  evals {record['n_fev']}")
            return record["n_fev"] + record["n_gev"] >= start.cap

        if progress:
            sys.stderr.write(f"{start.label}: compiling and evaluating the start points...\n")
            sys.stderr.flush()
        out = base.run(
            METHODS[method],
            jax.random.PRNGKey(seed),
            start.problem,
            run.config,
            max_steps=start.steps,
            callback=callback,
            checkpoint_dir=start.ckpt,
            checkpoint_every=checkpoint_every,
            checkpoint_seconds=checkpoint_seconds,
            checkpoint_extra=start.wall_so_far(t_start),
            block_steps=block_steps,
            max_evaluations=budget,
            on_checkpoint=start.on_checkpoint,
        )
        if bar is not None:
            bar.close()
        return _finish(run, start, out, t_start)
    finally:
        if claim is not None:
            claim.release()


def optimize_lanes(
    method: str,
    preset: str,
    seeds: Sequence[int],
    budget: int | None = None,
    *,
    options: dict[str, Any] | None = None,
    evaluator: Evaluator | None = None,
    penalty_weight_J: float | None = None,
    out_dirs: Sequence[str | os.PathLike[str] | None] | None = None,
    checkpoint_seconds: float | None = DEFAULT_CHECKPOINT_SECONDS,
    block_steps: int = DEFAULT_BLOCK_STEPS,
) -> list[dict[str, Any]]:
    """:func:`optimize` for several seeds at once, as lanes of one program
    (:func:`baxter_jax.optim.run_lanes`); returns one ``best.json`` record per seed.

    Each seed's folder (``out_dirs``, new folders or None) is what :func:`optimize` writes, and an
    interrupted one resumes alone with ``optimize(..., resume_dir=folder)``. On a GPU many seeds
    then cost a few runs' time (32 CMA-ES seeds: 2.1 s instead of 13.3 s on one H100, programs
    compiled); each lane is its seed's run up to the rounding of the batched program, which can
    send a lane on another path (on XLA:CPU the last bits differ from the run alone; on a GPU
    the run alone is not bitwise reproducible across programs either). ``wall_s`` is the lanes'
    common wall time. No progress bar.
    """
    t_start = time.perf_counter()
    seeds = list(seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"optimize_lanes needs distinct seeds, got {seeds}")
    dirs = [None if d is None else os.fspath(d) for d in (out_dirs or [None] * len(seeds))]
    if len(dirs) != len(seeds):
        raise ValueError(f"out_dirs has {len(dirs)} entries for {len(seeds)} seeds")
    runs = []
    for seed in seeds:
        runs.append(
            _prepare(
                method,
                preset,
                seed,
                budget,
                options,
                evaluator,
                None,
                None,
                penalty_weight_J,
                None,
                0,
                checkpoint_seconds,
                block_steps,
            )
        )
    claims = []
    try:
        for i, d in enumerate(dirs):
            if d is not None:
                claims.append(claim_results_dir(d, "optimize", resume=False))
                runs[i] = dataclasses.replace(
                    runs[i], out_dir=d, stored={"run": runs[i].identity, "parts": []}
                )
        starts = [_start(run, resuming=False) for run in runs]
        outs = base.run_lanes(
            METHODS[method],
            [jax.random.PRNGKey(seed) for seed in seeds],
            starts[0].problem,
            runs[0].config,
            max_steps=starts[0].steps,
            checkpoint_dirs=[s.ckpt for s in starts],
            checkpoint_seconds=checkpoint_seconds,
            checkpoint_extras=[s.wall_so_far(t_start) for s in starts],
            on_checkpoints=[s.on_checkpoint for s in starts],
            block_steps=block_steps,
            max_evaluations=budget,
        )
        return [
            _finish(run, start, out, t_start)
            for run, start, out in zip(runs, starts, outs, strict=True)
        ]
    finally:
        for claim in claims:
            claim.release()


@dataclasses.dataclass(frozen=True)
class _Prepared:
    """A validated run of :func:`optimize`: its settings, identity and (once claimed) folder."""

    method: str
    preset: str
    seed: int
    budget: int | None
    config: Any
    evaluator: Evaluator
    formulation: Formulation
    box: tuple[Any, Any] | None
    reference: tuple[Any, Any] | None
    max_steps: int | None
    identity: dict[str, Any]
    out_dir: str | None = None
    stored: dict[str, Any] | None = None


def _prepare(
    method: str,
    preset: str,
    seed: int,
    budget: int | None,
    options: dict[str, Any] | None,
    evaluator: Evaluator | None,
    box: tuple[Any, Any] | None,
    reference: tuple[Any, Any] | None,
    penalty_weight_J: float | None,
    max_steps: int | None,
    checkpoint_every: int,
    checkpoint_seconds: float | None,
    block_steps: int,
) -> _Prepared:
    """Validate :func:`optimize`'s arguments; the effective config and the run's identity."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {tuple(METHODS)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
    _check_int("seed", seed, 0, 2**32 - 1)
    if budget is not None:
        _check_int("budget (evaluations)", budget, 1)
    if max_steps is not None:
        _check_int("max_steps", max_steps, 1)
    _check_int("checkpoint_every", checkpoint_every, 0)
    if checkpoint_seconds is not None:
        base.check_range("checkpoint_seconds", checkpoint_seconds, 0.0, None)
    _check_int("block_steps", block_steps, 1)
    options = dict(options or {})
    formulation = (
        Formulation(preset)
        if penalty_weight_J is None
        else Formulation(preset, penalty_weight_J=penalty_weight_J)
    )
    config = optimizer_config(method, budget, options)
    evaluator = evaluator or evaluator_for()
    check_time_grid(evaluator)
    if box is not None:
        box = tuple(b.tolist() for b in check_box(box))
    if reference is not None:
        reference = tuple(v.tolist() for v in validate_coefficients(*reference))
        if len(reference[0]) != params.N_JOINTS:
            raise ValueError("reference must be one coefficient set (B, C), 7 values each")
    identity = _json_normal(
        {
            "method": method,
            "preset": preset,
            "seed": int(seed),
            "budget_evaluations": budget,
            "optimizer_config": dataclasses.asdict(config),
            "penalty_weight_J": formulation.penalty_weight_J if formulation.penalized else None,
            "model": evaluator.settings(),
            **({"task": _task_record(evaluator.task)} if not _study_move(evaluator.task) else {}),
            **({"box": list(box)} if box is not None else {}),
            **({"reference": list(reference)} if reference is not None else {}),
        }
    )
    return _Prepared(
        method, preset, int(seed), budget, config, evaluator, formulation, box, reference,
        max_steps, identity,
    )  # fmt: skip


def _check_same_run(folder: str, stored: dict[str, Any], identity: dict[str, Any]) -> None:
    """Refuse to resume ``folder`` when its stored run differs from ``identity``."""
    run = stored["run"]
    if isinstance(run.get("optimizer_config"), dict) and run.get("method") in METHODS:
        # folders written before the options were renamed (tolfun, bounds, ftol ...)
        run["optimizer_config"] = METHODS[run["method"]].Config.resolve_aliases(
            run["optimizer_config"]
        )
    if run != identity:
        diff = sorted(k for k in set(run) | set(identity) if run.get(k) != identity.get(k))
        details = "; ".join(f"{k}: stored {run.get(k)!r}, now {identity.get(k)!r}" for k in diff)
        raise ValueError(f"cannot resume {folder}: it is a different run ({details})")


@dataclasses.dataclass(frozen=True)
class _Started:
    """A run's problem, step counts and checkpoint folder, its config.json written."""

    problem: base.BoxProblem
    label: str
    total: int
    steps: int
    cap: float
    ckpt: str | None
    wall_before: float
    on_checkpoint: Any

    def wall_so_far(self, t_start: float) -> Any:
        """``() -> {"wall_s": ...}``: the wall time of every part of the run so far."""
        return lambda: {"wall_s": self.wall_before + time.perf_counter() - t_start}


def _start(run: _Prepared, resuming: bool) -> _Started:
    """Before a run of :func:`optimize` (its folder, if any, claimed): write its config.json and
    find how far an earlier part of it got."""
    total = _total_steps(run.method, run.config)
    steps = total if run.max_steps is None else min(total, run.max_steps)
    ckpt = None if run.out_dir is None else os.path.join(run.out_dir, CHECKPOINT)
    wall_before = 0.0
    cap = math.inf if run.budget is None else run.budget
    if ckpt is not None:
        run.stored.setdefault("parts", []).append(run_info())
        write_json_atomic(os.path.join(run.out_dir, "config.json"), run.stored)
        saved = base.read_checkpoint(ckpt) if resuming and os.path.isdir(ckpt) else None
        if saved is not None:
            wall_before = float(saved["extra"].get("wall_s", 0.0))
            if (
                saved["step"]
                and saved["history"]["n_fev"][-1] + saved["history"]["n_gev"][-1] >= cap
            ):
                steps = saved["step"]  # the budget ended it: reload, do not step again
    history_csv = None if run.out_dir is None else os.path.join(run.out_dir, "history.csv")
    return _Started(
        problem=_problem(run.evaluator, run.formulation, run.box),
        label=f"{run.method}/{run.preset}/seed {run.seed}",
        total=total,
        steps=steps,
        cap=cap,
        ckpt=ckpt,
        wall_before=wall_before,
        on_checkpoint=None
        if history_csv is None
        else lambda history: _write_history(history_csv, history),
    )


def _finish(run: _Prepared, start: _Started, out: base.RunOutput, t_start: float) -> dict[str, Any]:
    """After a run of :func:`optimize`: its report, best.json, history and trajectory."""
    method, preset, seed, evaluator = run.method, run.preset, run.seed, run.evaluator
    budget, reference, out_dir, cap = run.budget, run.reference, run.out_dir, start.cap
    total, wall_before = start.total, start.wall_before
    result = out.result
    n_eval = result.n_fev + result.n_gev
    history = {k: np.asarray(v).tolist() for k, v in out.history.items()}
    stop = "budget" if out.stop in ("callback", "max_evaluations") or n_eval >= cap else out.stop
    complete = stop in ("optimizer", "budget") or len(history["step"]) >= total

    # The report: an independent host-side evaluation of the best point and the references.
    x = np.asarray(result.x, np.float64)
    B, C = x[:7], x[7:]
    ref_sets = (
        {name: params.COEFFICIENT_SETS[name] for name in REFERENCE_SETS}
        if _study_move(evaluator.task)
        else {}
    )
    if reference is not None:
        ref_sets["reference"] = reference
    refs = list(ref_sets.values())
    minima = list(getattr(result, "minima", ()))
    rows_B = np.array([B] + [r[0] for r in refs] + [m.x[:7] for m in minima])
    rows_C = np.array([C] + [r[1] for r in refs] + [m.x[7:] for m in minima])
    reports = evaluate_rows(evaluator, rows_B, rows_C)
    record = evaluate_record(evaluator, B, C, report=type(reports)(*(f[0] for f in reports)))
    references = {name: float(reports.energy_J[1 + i]) for i, name in enumerate(ref_sets)}
    energy = record["energy_J"]
    baseline = "reference" if reference is not None else "nominal"
    saving = _saving_percent(energy, references[baseline]) if baseline in references else None
    wall_s = wall_before + time.perf_counter() - t_start
    best = {
        "method": method,
        "preset": preset,
        "seed": int(seed),
        "budget_evaluations": budget,
        "best_energy_J": energy,
        "objective_J": float(result.fun),
        "B": B.tolist(),
        "C": C.tolist(),
        "feasible_strict": feasible(record),
        "evaluations": result.n_fev,
        "gradient_evaluations": result.n_gev,
        "steps": len(history["step"]),
        "total_steps": total,
        "iterations": result.n_steps,
        "stop": stop,
        "reason": result.reason,
        "complete": bool(complete),
        "wall_s": wall_s,
        "references_J": references,
        "saving_percent": saving,
        "saving_vs": baseline if saving is not None else None,
        "saving_vs_nominal_percent": saving if baseline == "nominal" else None,
        "beats": {name: bool(energy < e) for name, e in references.items()},
        "report": record,
        "out_dir": out_dir,
    }
    if method == "multistart":
        best["lane_stops"] = dict(collections.Counter(result.lane_reason))
        best["minima"] = [
            {
                "B": m.x[:7].tolist(),
                "C": m.x[7:].tolist(),
                "objective_J": m.fun,
                "energy_J": float(reports.energy_J[1 + len(refs) + i]),
                "feasible_strict": bool(
                    reports.torque_limit_ok[1 + len(refs) + i]
                    & reports.velocity_limit_ok[1 + len(refs) + i]
                    & reports.arrival_ok[1 + len(refs) + i]
                ),
                "lanes": list(m.lanes),
                "converged": m.converged,
            }
            for i, m in enumerate(minima)
        ]
    if out_dir is not None:
        _write_history(os.path.join(out_dir, "history.csv"), history)
        export_trajectory(
            evaluator, B, C, os.path.join(out_dir, "trajectory"), label=f"{start.label}: best"
        )
        write_json_atomic(os.path.join(out_dir, "best.json"), best)
        if method == "multistart":
            write_json_atomic(os.path.join(out_dir, "minima.json"), best["minima"])
    return best
