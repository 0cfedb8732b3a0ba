"""The study's experiment in simulation: closed-loop runs, collision verdicts, the nominal's origin.

- `simulate`: one trajectory under Baxter's PD loop in C MuJoCo -> plain JSON-able measurements.
- `clearance_sweep`: the collision verdict of each coefficient set at every object clearance.
- `fit_nominal`: a rate-limited position step executed by the PD loop, fitted with A tanh(B t^C) + D
  per joint (where the study says its nominal came from), next to Table 4.
- `mjx_rollout`: the batched MJX closed loop with the right compiler options for the device.
- `experiment_stage` / `report_section`: the nominal, Table 5 and given optima, as a record and as
  Markdown (the Eq. 23 analogue, the collision table with the clearance sweep, the figures).
"""

from __future__ import annotations

import concurrent.futures
import functools
import inspect
import itertools
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from baxter_jax import params
from baxter_jax.energy import Evaluator, Task, cpu_compiler_options, validate_coefficients
from baxter_jax.params import ArmParams
from baxter_jax.physics import closed_loop, control
from baxter_jax.physics.closed_loop import Gains, Rollout
from baxter_jax.util.io import mark_non_finite, write_json_atomic

STUDY_SETS = ("nominal", "paper-ga", "paper-gs")


@functools.lru_cache(maxsize=8)
def _evaluator(task: Task, arm: ArmParams | None) -> Evaluator:
    with jax.enable_x64(True):
        return Evaluator(task, arm, backend="rnea", dtype="float64")


def model_energy_J(B, C, task: Task, arm: ArmParams | None = None) -> float:
    """The model's inverse-dynamics energy (J) of one set on `task`'s grid (rnea, float64)."""
    with jax.enable_x64(True):
        report = _evaluator(task, arm).evaluate(np.asarray(B)[None], np.asarray(C)[None])
        return float(report.energy_J[0])


def simulate_rollout(
    B,
    C,
    *,
    controller: str = control.DEFAULT_CONTROLLER,
    dt: float = params.SIM_TIMESTEP_S,
    task: Task | None = None,
    clearance_m: float = params.OBJECT_CLEARANCE_M,
    with_object: bool = True,
    hold_hz: float | None = None,
    gains: Gains | None = None,
    arm: ArmParams | None = None,
    reference_override: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[dict[str, Any], Rollout]:
    """`simulate`'s result and the per-step `Rollout` behind it (for figures and renders)."""
    job = {
        "B": B,
        "C": C,
        "controller": controller,
        "dt": dt,
        "task": task,
        "clearance_m": clearance_m,
        "with_object": with_object,
        "hold_hz": hold_hz,
        "gains": gains,
        "arm": arm,
        "reference_override": reference_override,
    }
    return simulate_many([job], workers=1)[0]


# Closed loops are run side by side in processes when there are at least this many physics steps
# in all (about 10 s of one core): each is a Python loop over MuJoCo steps, which holds the GIL.
PARALLEL_MIN_STEPS = 200_000
# The keywords of a job and their defaults: simulate_rollout's signature is their one owner.
_LOOP_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(simulate_rollout).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY
}


def simulate_many(
    jobs: Sequence[Mapping[str, Any]],
    keep_rollouts: Sequence[bool] | None = None,
    workers: int | None = None,
    timings: dict[str, Any] | None = None,
) -> list[tuple[dict[str, Any], Rollout | None]]:
    """`simulate_rollout(**job)` for every job (``B``, ``C`` and `simulate_rollout`'s keywords).

    The closed loops run side by side in up to ``workers`` processes (default every core, or
    ``BAXTER_JAX_WORKERS``: :func:`baxter_jax.util.parallel.default_workers`; spawned; they
    import no JAX: :mod:`baxter_jax.physics.closed_loop`; only where the jobs have
    :data:`PARALLEL_MIN_STEPS` physics steps in all). Here, each distinct reference is computed
    once before and the model energies while they run. Each loop is the same C MuJoCo arithmetic
    in any process, so results do not depend on ``workers``. ``keep_rollouts[i]`` False returns
    None for job i's rollout (not sent back). ``timings``, if given, receives the processes used,
    the seconds of the references (``references_s``), of the closed loops themselves summed over
    the jobs (``loops_s``), of the whole pool (``pool_s``: process starts and imports too, the
    energies beside them) and of the model energies (``energies_s``).
    """
    from baxter_jax.util.parallel import default_workers

    keep = [True] * len(jobs) if keep_rollouts is None else [bool(k) for k in keep_rollouts]
    if len(keep) != len(jobs):
        raise ValueError(f"keep_rollouts has {len(keep)} entries for {len(jobs)} jobs")
    prepared = []
    for job in jobs:
        unknown = set(job) - {"B", "C", *_LOOP_DEFAULTS}
        if unknown:
            raise TypeError(f"unknown simulation keywords {sorted(unknown)}")
        B, C = validate_coefficients(job["B"], job["C"])
        loop = {**_LOOP_DEFAULTS, **{k: v for k, v in job.items() if k not in ("B", "C")}}
        loop["task"] = loop["task"] or Task()
        control.check_controller(loop["controller"])
        prepared.append((B, C, loop))
    workers = default_workers(limit=None) if workers is None else workers
    t0 = time.perf_counter()
    # What each loop sends, computed here (JAX, float64) once per set and grid: the workers then
    # need numpy and C MuJoCo only (physics/closed_loop.py), not JAX.
    references: dict[tuple[Any, ...], tuple[np.ndarray, ...]] = {}

    def reference(B: np.ndarray, C: np.ndarray, loop: dict[str, Any]) -> tuple[np.ndarray, ...]:
        task, override = loop["task"], loop["reference_override"]
        key = (B.tobytes(), C.tobytes(), task, loop["dt"], loop["hold_hz"])
        if override is not None or key not in references:
            refs = control.loop_references(
                B, C, task.start_deg, task.end_deg, task.t_final_s, loop["dt"], loop["hold_hz"],
                override,
            )  # fmt: skip
            if override is None:
                references[key] = refs
            return refs
        return references[key]

    runs = [
        {
            **{k: loop[k] for k in ("arm", "clearance_m", "with_object", "dt", "controller")},
            "gains": loop["gains"],
            **dict(zip(("t", "q_ref", "qd_ref", "qdd_ref"), reference(B, C, loop), strict=True)),
        }
        for B, C, loop in prepared
    ]
    references_s = time.perf_counter() - t0
    steps = sum(run["t"].size - 1 for run in runs)
    pool = None
    t_pool = time.perf_counter()
    if workers > 1 and len(runs) > 1 and steps >= PARALLEL_MIN_STEPS:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        used = min(workers, len(runs))
        pool = ProcessPoolExecutor(used, mp_context=multiprocessing.get_context("spawn"))
        pending = pool.map(closed_loop.scene_run, runs, keep)
    else:
        used = 1
    # The model's energies depend on the set, grid and arm only, not on the controller or the
    # clearance: each distinct one is computed once (the sweeps repeat a set 18 times), here while
    # the workers run the loops.
    energies: dict[tuple[Any, ...], float] = {}

    def energy(B: np.ndarray, C: np.ndarray, task: Task, arm: ArmParams | None) -> float:
        key = (B.tobytes(), C.tobytes(), task, arm)
        if key not in energies:
            energies[key] = model_energy_J(B, C, task, arm)
        return energies[key]

    try:
        t1 = time.perf_counter()
        for (B, C, loop), run in zip(prepared, runs, strict=True):
            task = loop["task"]
            energy(B, C, task, loop["arm"])  # on the task's grid and the steps' (as _result asks)
            energy(
                B, C, Task(task.start_deg, task.end_deg, task.t_final_s, run["t"].size), loop["arm"]
            )
        energies_s = time.perf_counter() - t1
        if pool is None:
            loops = [closed_loop.scene_run(run, k) for run, k in zip(runs, keep, strict=True)]
        else:
            loops = list(pending)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    pool_s = time.perf_counter() - t_pool
    out = [
        (_result(B, C, n_t, meas, energy=energy, **loop), r)
        for (B, C, loop), (r, meas, n_t, _) in zip(prepared, loops, strict=True)
    ]
    if timings is not None:
        timings.update(
            processes=used,
            loops_s=sum(seconds for *_, seconds in loops),
            pool_s=pool_s,
            references_s=references_s,
            energies_s=energies_s,
        )
    return out


def _result(
    B, C, n_t: int, meas: dict[str, Any], *, controller, dt, task, clearance_m, with_object,
    hold_hz, gains, arm, reference_override, energy=model_energy_J,
) -> dict[str, Any]:  # fmt: skip
    """`simulate`'s record: the measurements beside the model's energies on both grids (the task's,
    and the physics steps' n_t + 1 samples; ``energy(B, C, task, arm)`` computes them)."""
    del reference_override
    model_J = energy(B, C, task, arm)
    step_task = Task(task.start_deg, task.end_deg, task.t_final_s, n_t + 1)
    model_step_J = energy(B, C, step_task, arm)
    return {
        "controller": controller,
        "dt_s": dt,
        "hold_hz": hold_hz,
        "t_final_s": task.t_final_s,
        "B": B.tolist(),
        "C": C.tolist(),
        "clearance_m": clearance_m if with_object else None,
        "gains": {
            "kp_Nm_rad": list((gains or Gains()).kp),
            "kd_Nm_s_rad": list((gains or Gains()).kd),
        },
        "model_energy_J": model_J,
        "model_energy_step_grid_J": model_step_J,
        **meas,
        "energy_difference_percent": 100.0 * (meas["measured_energy_J"] / model_step_J - 1.0),
    }


def simulate(B, C, **kwargs) -> dict[str, Any]:
    """Run B, C (7,) in closed loop in C MuJoCo and measure it; plain JSON-able values.

    Keywords (see `simulate_rollout`): controller ('pd', 'pd-gravity' default, 'pd-feedforward'),
    dt (s), task (`energy.Task`), clearance_m (the object's gap at the goal pose), with_object,
    hold_hz (None: the reference at every step), gains, arm. `model_energy_J` is the model's
    energy on the task's grid; `energy_difference_percent` compares the measured energy with the model
    on the physics step grid (`model_energy_step_grid_J`), so it isolates the closed loop from the
    quadrature.
    """
    return simulate_rollout(B, C, **kwargs)[0]


def clearance_sweep(
    sets: Mapping[str, tuple[Any, Any]],
    clearances_m: Sequence[float] = params.CLEARANCE_SWEEP_M,
    **kwargs,
) -> dict[str, list[dict[str, Any]]]:
    """The collision verdict of every named set at every clearance: {name: [collision per clearance]}.

    Each entry: clearance_m plus `measurements`' collision fields. kwargs go to `simulate`.
    """
    jobs = _sweep_jobs(sets, clearances_m, kwargs)
    return _sweep_record(sets, jobs, simulate_many(jobs, [False] * len(jobs)))


def _sweep_jobs(sets, clearances_m, kwargs) -> list[dict[str, Any]]:
    return [
        {"B": B, "C": C, "clearance_m": float(c), **kwargs}
        for c in clearances_m
        for B, C in sets.values()
    ]


def _sweep_record(sets, jobs, results) -> dict[str, list[dict[str, Any]]]:
    """{name: [collision per clearance]} of `_sweep_jobs`' jobs (every set, clearance by clearance)."""
    out: dict[str, list[dict[str, Any]]] = {name: [] for name in sets}
    for name, (job, (res, _)) in zip(
        itertools.cycle(sets), zip(jobs, results, strict=True), strict=False
    ):
        out[name].append({"clearance_m": job["clearance_m"], **res["collision"]})
    return out


def _s_curve_deg(t: np.ndarray, A: float, B: float, C: float, D: float) -> np.ndarray:
    return A * np.tanh(B * t**C) + D


def _arrival_s(t: np.ndarray, y_deg: np.ndarray, end_deg: float) -> float | None:
    """First time after which the angle stays within ARRIVAL_TOLERANCE_DEG of its end (None: never)."""
    outside = np.nonzero(np.abs(y_deg - end_deg) > params.ARRIVAL_TOLERANCE_DEG)[0]
    if outside.size == 0:
        return float(t[0])
    return float(t[outside[-1] + 1]) if outside[-1] + 1 < t.size else None


def rate_limited_target(task: Task, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A position target stepping from start to end, rate-limited at the velocity limits.

    q (N + 1, 7) rad on the physics grid; the command carries no velocity or acceleration (zeros), as
    a position command does.
    """
    t = np.arange(control.n_steps(task.t_final_s, dt) + 1) * dt
    start, end = np.radians(task.start_deg), np.radians(task.end_deg)
    travel = np.minimum(np.abs(end - start), np.asarray(params.VELOCITY_LIMIT_RAD_S) * t[:, None])
    q = start + np.sign(end - start) * travel
    return q, np.zeros_like(q), np.zeros_like(q)


def fit_nominal(
    *,
    controller: str = control.DEFAULT_CONTROLLER,
    dt: float = params.SIM_TIMESTEP_S,
    task: Task | None = None,
    gains: Gains | None = None,
) -> dict[str, Any]:
    """Execute a rate-limited position step with the PD loop and fit A tanh(B t^C) + D per joint.

    Least squares (scipy) on the executed angles in degrees, sampled on the task's grid; B > 0,
    C in [1, 10]. Returns per joint the fitted A, B, C, D, the RMS and peak residual (deg), and
    Table 4's nominal B, C beside them.
    """
    task = task or Task()
    target = rate_limited_target(task, dt)
    _, r = simulate_rollout(
        params.NOMINAL_B,
        params.NOMINAL_C,
        controller=controller,
        dt=dt,
        task=task,
        with_object=False,
        gains=gains,
        reference_override=target,
    )
    every = max(1, round((task.t_final_s / (task.n_samples - 1)) / dt))
    t = np.arange(r.q_rad.shape[0])[::every] * dt
    q_deg = np.degrees(r.q_rad[::every])
    joints = []
    for j, name in enumerate(params.JOINT_NAMES):
        y = q_deg[:, j]
        A0, D0 = task.end_deg[j] - task.start_deg[j], task.start_deg[j]
        best = None
        for B0, C0 in ((params.NOMINAL_B[j], params.NOMINAL_C[j]), (1.0, 2.0), (0.3, 1.5)):
            fit = scipy.optimize.least_squares(
                lambda x, y=y: _s_curve_deg(t, *x) - y,
                x0=(A0, B0, C0, D0),
                bounds=((-np.inf, 1e-9, 1.0, -np.inf), (np.inf, np.inf, 10.0, np.inf)),
                x_scale="jac",
            )
            if best is None or fit.cost < best.cost:
                best = fit
        A, B, C, D = (float(v) for v in best.x)
        res = best.fun
        nominal_deg = _s_curve_deg(t, A0, params.NOMINAL_B[j], params.NOMINAL_C[j], D0)
        joints.append(
            {
                "joint": name.upper(),
                "A_deg": A,
                "B": B,
                "C": C,
                "D_deg": D,
                "rms_residual_deg": float(np.sqrt(np.mean(res**2))),
                "max_residual_deg": float(np.max(np.abs(res))),
                "table4_B": params.NOMINAL_B[j],
                "table4_C": params.NOMINAL_C[j],
                "executed_arrival_s": _arrival_s(t, y, task.end_deg[j]),
                "table4_arrival_s": _arrival_s(t, nominal_deg, task.end_deg[j]),
            }
        )
    return {
        "controller": controller,
        "dt_s": dt,
        "velocity_limit_rad_s": list(params.VELOCITY_LIMIT_RAD_S),
        "joints": joints,
    }


@functools.cache
def mjx_rollout(dtype=jnp.float32, **kwargs) -> control.MjxRollout:
    """A batched MJX closed-loop evaluator with the device's MJX compiler options (see MjxRollout).

    Cached per setting (hashable keywords), so repeated uses share its compiled chunk."""
    return control.MjxRollout(dtype=dtype, compiler_options=cpu_compiler_options("mjx"), **kwargs)


def optimize_tracked(
    method: str = "cmaes",
    preset: str = "strict",
    seed: int = 0,
    budget: int | None = None,
    *,
    options: Mapping[str, Any] | None = None,
    controller: str = control.DEFAULT_CONTROLLER,
    dt: float = params.SIM_TIMESTEP_S,
    task: Task | None = None,
    chunk_size: int = 256,
    penalty_weight_J: float = params.PENALTY_WEIGHT_J,
) -> dict[str, Any]:
    """Minimize what the robot spends under its controller: the closed-loop measured energy of
    batched MJX rollouts, driven through the optimizers' ask/tell (GA or CMA-ES).

    The objective of a candidate is its measured energy (J) over the run, plus the strict
    penalty of its model report under ``preset='strict'`` (torque and velocity limits, arrival
    within 0.5 deg; the relaxation phase of CMA-ES uses the measured energy alone). ``budget`` and
    ``options`` as in :func:`~baxter_jax.studies.optimization.optimize`. Returns the best (B, C),
    its objective, its measured energy in the C MuJoCo loop, its model energy and the counts.
    """
    from baxter_jax.energy import penalty
    from baxter_jax.optim import cmaes, ga
    from baxter_jax.problem import make_problem
    from baxter_jax.studies.optimization import optimizer_config

    modules = {"ga": ga, "cmaes": cmaes}
    if method not in modules:
        raise ValueError(f"the tracked objective runs with {tuple(modules)}, got {method!r}")
    task = task or Task()
    module, config = modules[method], optimizer_config(method, budget, dict(options or {}))
    evaluator = Evaluator(task, dtype="float32")  # the model report of the strict penalty
    problem = make_problem(preset, evaluator)  # the box and scaling; its fun is not called
    rollout = mjx_rollout(
        controller=controller,
        start_deg=task.start_deg,
        end_deg=task.end_deg,
        t_final_s=task.t_final_s,
        dt=dt,
        chunk_size=chunk_size,
    )

    def measured(x: np.ndarray, penalized: bool) -> np.ndarray:
        B, C = x[:, : params.N_JOINTS], x[:, params.N_JOINTS :]
        value = rollout(B, C)["measured_energy_J"].astype(np.float64)
        if penalized:
            value = value + np.asarray(penalty(evaluator.evaluate(B, C), penalty_weight_J))
        return value.astype(problem.dtype)  # the optimizer state's dtype

    key = jax.random.PRNGKey(seed)
    if method == "ga":
        x0 = np.asarray(ga.initial_population(key, problem, config), np.float64)
        state = ga.init(key, problem, config, values=measured(x0, problem.relaxation is None))
        n_fev = x0.shape[0]
    else:
        state, n_fev = cmaes.init(key, problem, config), 0
    for _ in range(config.max_generations):
        if bool(module.metrics(state)["stopped"]):
            break
        target = module.objective(state, problem)
        state, x = module.ask(state, problem, config)
        x = np.asarray(x, np.float64)
        state = module.tell(
            state, x, measured(x, target is problem and preset == "strict"), problem, config
        )
        n_fev += x.shape[0]
    best = module.result(state, problem, config)
    B, C = best.x[: params.N_JOINTS], best.x[params.N_JOINTS :]
    executed = simulate(B, C, controller=controller, dt=dt, task=task, with_object=False)
    return {
        "method": method,
        "preset": preset,
        "seed": int(seed),
        "controller": controller,
        "objective_J": float(best.fun),
        "B": np.asarray(B).tolist(),
        "C": np.asarray(C).tolist(),
        "measured_energy_J": executed["measured_energy_J"],
        "model_energy_J": executed["model_energy_J"],
        "evaluations": int(n_fev),
        "reason": best.reason,
    }


# ---- results files ------------------------------------------------------------------------------


# ---- the experiment stage -----------------------------------------------------------------------

# What figures need from the stage: {label: (result, rollout)} of the default controller's runs, the
# name of the optimum shown against the nominal, and the folder; returns {figure: relative path}.
FigureWriter = Callable[[Path, Mapping[str, tuple[dict[str, Any], Rollout]], str], dict[str, str]]


def experiment_stage(
    out_dir: str | os.PathLike[str],
    sets: Mapping[str, tuple[Any, Any]] | None = None,
    *,
    controllers: Sequence[str] = control.CONTROLLERS,
    dt: float = params.SIM_TIMESTEP_S,
    clearances_m: Sequence[float] = params.CLEARANCE_SWEEP_M,
    task: Task | None = None,
    figures: FigureWriter | None = None,
    with_fit: bool = True,
) -> dict[str, Any]:
    """Run the nominal, the study's Table 5 sets and `sets` (name -> (B, C)) in closed loop.

    Every set under every controller (energy, tracking, saturation, collision at the default
    clearance), the clearance sweep under every controller, the nominal fit, and, with
    `figures` (e.g. `sim_figures.experiment_figures`), the figures and media in `out_dir`. Writes
    `out_dir/experiment.json` and returns the same JSON-able record; its ``wall_s`` has the
    seconds of the closed loops (and ``closed_loop_pool``: `simulate_many`'s ``timings``), the
    fit and the figures.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    task = task or Task()
    all_sets = {name: params.COEFFICIENT_SETS[name] for name in STUDY_SETS}
    all_sets.update(sets or {})
    # Every closed loop of the stage in one batch of jobs, side by side (simulate_many).
    named = [(name, ctrl) for name in all_sets for ctrl in controllers]
    jobs = [
        {"B": all_sets[name][0], "C": all_sets[name][1], "controller": ctrl, "dt": dt, "task": task}
        for name, ctrl in named
    ]
    sweeps = {
        ctrl: _sweep_jobs(all_sets, clearances_m, {"controller": ctrl, "dt": dt, "task": task})
        for ctrl in controllers
    }
    keep = [ctrl == control.DEFAULT_CONTROLLER for _, ctrl in named]
    sweep_jobs = [job for js in sweeps.values() for job in js]
    t0 = time.perf_counter()
    loop_timings: dict[str, Any] = {}

    def fit() -> tuple[dict[str, Any], float]:
        t_fit = time.perf_counter()
        return fit_nominal(dt=dt, task=task), time.perf_counter() - t_fit

    # the fit runs its own loop in a thread here, beside the workers' (it needs no result of theirs)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="baxter-jax-fit") as beside:
        fitting = beside.submit(fit) if with_fit else None
        done = simulate_many(
            jobs + sweep_jobs, keep + [False] * len(sweep_jobs), timings=loop_timings
        )
        wall_s = {"closed_loops": time.perf_counter() - t0, "closed_loop_pool": loop_timings}
        fitted = fitting.result() if fitting is not None else None  # raises the fit's error
    runs: dict[str, dict[str, Any]] = {name: {} for name in all_sets}
    default_runs: dict[str, tuple[dict[str, Any], Rollout]] = {}
    for (name, ctrl), (res, r) in zip(named, done[: len(jobs)], strict=True):
        runs[name][ctrl] = res
        if ctrl == control.DEFAULT_CONTROLLER:
            default_runs[name] = (res, r)
    rest = iter(done[len(jobs) :])
    swept = {
        ctrl: _sweep_record(all_sets, js, [next(rest) for _ in js]) for ctrl, js in sweeps.items()
    }
    optima = [n for n in all_sets if n != "nominal"]
    shown = (
        min(optima, key=lambda n: runs[n][controllers[0]]["model_energy_J"])
        if optima
        else "nominal"
    )
    record: dict[str, Any] = {
        "task": {
            "start_deg": list(task.start_deg),
            "end_deg": list(task.end_deg),
            "t_final_s": task.t_final_s,
        },
        "dt_s": dt,
        "controllers": list(controllers),
        "default_controller": control.DEFAULT_CONTROLLER,
        "object_clearance_m": params.OBJECT_CLEARANCE_M,
        "runs": runs,
        "savings": _savings(runs, controllers),
        "clearance_sweep": swept,
        "shown_optimum": shown,
    }
    if with_fit:
        record["nominal_fit"], wall_s["nominal_fit"] = fitted  # the fit's seconds: beside the loops
    if figures is not None and default_runs:
        t0 = time.perf_counter()
        record["figures"] = figures(out, default_runs, shown)
        wall_s["figures"] = time.perf_counter() - t0
    record["wall_s"] = wall_s
    write_json_atomic(out / "experiment.json", mark_non_finite(record))
    return record


def _savings(runs: Mapping[str, Mapping[str, dict[str, Any]]], controllers) -> dict[str, Any]:
    """Eq. 23 analogue: saving vs the nominal in theory (model) and in the simulated experiment."""
    if "nominal" not in runs:
        return {}
    out = {}
    for name, by_ctrl in runs.items():
        if name == "nominal":
            continue
        out[name] = {}
        for ctrl in controllers:
            nom, opt = runs["nominal"][ctrl], by_ctrl[ctrl]
            theory = nom["model_energy_J"] - opt["model_energy_J"]
            measured = nom["measured_energy_J"] - opt["measured_energy_J"]
            out[name][ctrl] = {
                "theory_saving_J": theory,
                "measured_saving_J": measured,
                "theory_saving_percent": 100.0 * theory / nom["model_energy_J"],
                "measured_saving_percent": 100.0 * measured / nom["measured_energy_J"],
            }
    return out


def _row(cells: Sequence[Any]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _contact_cell(col: Mapping[str, Any] | None) -> str:
    if col is None:
        return "n/a"
    if col["first_contact_s"] is None:
        return "no contact"
    return (
        f"hit at {col['first_contact_s']:.2f} s, {col['peak_contact_force_N']:.1f} N, "
        f"moved {1e3 * col['object_displacement_m']:.1f} mm"
    )


def report_section(record: Mapping[str, Any]) -> str:
    """The Markdown section of the simulated experiment (report.md), from `experiment_stage`'s record."""
    ctrl0 = record["default_controller"]
    ctrls = record["controllers"]
    lines = [
        "## The experiment in simulation (MuJoCo as the robot)",
        "",
        (
            f"Baxter's joint PD loop (gains of Rethink's baxter_simulator), physics step "
            f"{1e3 * record['dt_s']:g} ms, Euler, reference sent every step; default controller "
            f"`{ctrl0}`. The study's robot is replaced by our model: the simulated measurement "
            "differs from the model only by what the closed loop adds (tracking error, PD, "
            "saturation)."
        ),
        "",
        (
            "### Energy: model vs simulated measurement (study Eq. 23: theory "
            f"{params.STUDY_GS_ENERGY_J} J vs experiment {params.STUDY_EQ23_MEASURED_ENERGY_J} J)"
        ),
        "",
        _row(["set", "model E (J)"] + [f"measured E, `{c}` (J)" for c in ctrls]),
        "|" + "---|" * (2 + len(ctrls)),
    ]
    for name, by_ctrl in record["runs"].items():
        model = by_ctrl[ctrls[0]]["model_energy_J"]
        cells = [
            f"{by_ctrl[c]['measured_energy_J']:.4f} ({by_ctrl[c]['energy_difference_percent']:+.3f} %)"
            for c in ctrls
        ]
        lines.append(_row([name, f"{model:.4f}"] + cells))
    lines += [
        "",
        "In parentheses: measured vs the model on the physics step grid.",
        "",
        "Saving vs the nominal, theory (model) vs simulated experiment:",
        "",
        _row(["optimum", "theory (J, %)"] + [f"measured `{c}` (J, %)" for c in ctrls]),
        "|" + "---|" * (2 + len(ctrls)),
    ]
    for name, by_ctrl in record["savings"].items():
        s0 = by_ctrl[ctrls[0]]
        cells = [
            f"{by_ctrl[c]['measured_saving_J']:.4f} ({by_ctrl[c]['measured_saving_percent']:.2f} %)"
            for c in ctrls
        ]
        lines.append(
            _row(
                [name, f"{s0['theory_saving_J']:.4f} ({s0['theory_saving_percent']:.2f} %)"] + cells
            )
        )
    lines += ["", "### Tracking under each controller", ""]
    lines += [
        _row(
            [
                "set",
                "controller",
                "max tracking error (deg)",
                "error at t_f (deg)",
                "saturated steps",
            ]
        ),
        "|---|---|---|---|---|",
    ]
    for name, by_ctrl in record["runs"].items():
        for c in ctrls:
            r = by_ctrl[c]
            lines.append(
                _row(
                    [
                        name,
                        c,
                        f"{max(r['max_tracking_error_deg']):.4f}",
                        f"{max(r['final_error_deg']):.4f}",
                        r["saturated_steps"],
                    ]
                )
            )
    sweeps = record.get("clearance_sweep") or {}
    for ctrl, sweep in sweeps.items():
        clearances = [e["clearance_m"] for e in next(iter(sweep.values()))]
        lines += [
            "",
            (
                f"### Collision with the target object, `{ctrl}` (study: the nominal hits it at "
                f"about {params.STUDY_CONTACT_TIME_S:g} s, the optimum does not)"
            ),
            "",
            _row(["set"] + [f"clearance {100 * c:g} cm" for c in clearances]),
            "|" + "---|" * (1 + len(clearances)),
        ]
        for name, entries in sweep.items():
            lines.append(_row([name] + [_contact_cell(e) for e in entries]))
        lines += ["", "Smallest hand-object gap over the run (mm; negative: penetration):", ""]
        lines += [
            _row(["set"] + [f"{100 * c:g} cm" for c in clearances]),
            "|" + "---|" * (1 + len(clearances)),
        ]
        for name, entries in sweep.items():
            lines.append(_row([name] + [f"{1e3 * e['min_hand_clearance_m']:.1f}" for e in entries]))
    if sweeps:
        lines += [
            "",
            (
                "The object sits on the gripper's approach axis beyond the goal pose; the clearance "
                "is its gap to the hand at the goal (rule fixed before any run, docs/simulation.md)."
            ),
        ]
    fit = record.get("nominal_fit")
    if fit:
        lines += [
            "",
            "### Where the nominal came from: a rate-limited position step, fitted with A tanh(B t^C) + D",
            "",
            _row(
                [
                    "joint",
                    "fitted B",
                    "Table 4 B",
                    "fitted C",
                    "Table 4 C",
                    "RMS residual (deg)",
                    "max residual (deg)",
                    "arrival (s): executed / Table 4",
                ]
            ),
            "|---|---|---|---|---|---|---|---|",
        ]
        for j in fit["joints"]:
            lines.append(
                _row(
                    [
                        j["joint"],
                        f"{j['B']:.4g}",
                        j["table4_B"],
                        f"{j['C']:.4g}",
                        j["table4_C"],
                        f"{j['rms_residual_deg']:.3f}",
                        f"{j['max_residual_deg']:.3f}",
                        f"{_f(j['executed_arrival_s'])} / {_f(j['table4_arrival_s'])}",
                    ]
                )
            )
    figs = record.get("figures") or {}
    if figs:
        lines += ["", "### Figures", ""]
        for caption, path in figs.items():
            lines += [f"![{caption}]({path})", "", f"*{caption}*", ""]
    lines += ["", "### Where the simulation and the study disagree, and why", ""]
    lines += _disagreements(record)
    return "\n".join(lines) + "\n"


def _f(x: float | None, digits: int = 2) -> str:
    return "never" if x is None else f"{x:.{digits}f}"


def _disagreements(record: Mapping[str, Any]) -> list[str]:
    """Named causes of each disagreement, read off the record."""
    ctrl0 = record["default_controller"]
    runs = record["runs"]
    out = []
    if "nominal" in runs and "paper-gs" in runs:
        nom, gs = runs["nominal"][ctrl0], runs["paper-gs"][ctrl0]
        saving = record["savings"]["paper-gs"][ctrl0]
        study_gap = params.STUDY_GS_ENERGY_J - params.STUDY_EQ23_MEASURED_ENERGY_J
        out.append(
            f"- Eq. 23: the study's GS optimum costs {params.STUDY_GS_ENERGY_J} J in theory and "
            f"{params.STUDY_EQ23_MEASURED_ENERGY_J} J measured ({study_gap:+.4f} J); ours "
            f"{gs['model_energy_J']:.4f} J in the model and {gs['measured_energy_J']:.4f} J "
            f"simulated under `{ctrl0}` ({gs['model_energy_J'] - gs['measured_energy_J']:+.4f} J). "
            + (
                "The simulated loop spends more than the model: its PD corrections of the tracking "
                "error cost energy, while the study measured slightly less than its theory."
                if gs["measured_energy_J"] > gs["model_energy_J"]
                else "Like the study, the simulated loop spends slightly less than the model."
            )
        )
        out.append(
            f"- Energy level: the saving of Table 5's GS set over the nominal is "
            f"{saving['theory_saving_percent']:.2f} % in theory and "
            f"{saving['measured_saving_percent']:.2f} % simulated, against the study's 20.3 %. "
            f"Cause: the model, not the loop: our arm (calibrated spring, URDF COMs, no products of "
            f"inertia) is not the study's unpublished one, so the GS set costs "
            f"{gs['model_energy_J']:.3f} J here (study {params.STUDY_GS_ENERGY_J} J) for a nominal "
            f"of {nom['model_energy_J']:.3f} J, and its optimum lies elsewhere."
        )
    default_c = record["object_clearance_m"]
    for ctrl, sweep in record.get("clearance_sweep", {}).items():
        at_default = {
            n: next((e for e in es if e["clearance_m"] == default_c), None)
            for n, es in sweep.items()
        }
        verdicts = ", ".join(
            f"{n} " + _contact_cell(e) for n, e in at_default.items() if e is not None
        )
        hit_counts = ", ".join(
            f"{n} {sum(e['first_contact_s'] is not None for e in es)}/{len(es)}"
            for n, es in sweep.items()
        )
        out.append(
            f"- Collision under `{ctrl}` at the default {100 * default_c:g} cm: {verdicts}; "
            f"clearances with contact: {hit_counts}."
        )
    if record.get("clearance_sweep"):
        out.append(
            "  Cause of any difference to the study: the object's place is unpublished, and ours, on "
            "the approach axis beyond the goal, is reached only by a hand that passes the goal pose "
            "(sag without gravity compensation, overshoot); a loop that tracks the S-curve closely "
            "never gets there. The study's robot moved jerkily (joint friction, backlash and the "
            "series-elastic actuators of the real arm are not in the model)."
        )
    fit = record.get("nominal_fit")
    if fit:
        ex = [j["executed_arrival_s"] for j in fit["joints"] if j["executed_arrival_s"] is not None]
        t4 = [j["table4_arrival_s"] for j in fit["joints"] if j["table4_arrival_s"] is not None]
        worst = max(j["max_residual_deg"] for j in fit["joints"])
        out.append(
            f"- Nominal fit: the rate-limited step executed by the loop arrives within "
            f"{params.ARRIVAL_TOLERANCE_DEG} deg after {min(ex, default=float('nan')):.2f}-"
            f"{max(ex, default=float('nan')):.2f} s, "
            f"Table 4's S-curves after {min(t4, default=float('nan')):.2f}-"
            f"{max(t4, default=float('nan')):.2f} s, and the fit leaves residuals up to {worst:.1f} deg "
            "(a rate-limited ramp is not an S-curve). Cause: the study's commands to its PD loop were "
            "slower than the velocity limits, and it does not say how; Table 4 cannot be recovered "
            "from the limits alone."
        )
    return out
