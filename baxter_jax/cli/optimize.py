"""`baxter-jax optimize`: one optimization into a resumable results folder."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from baxter_jax.choices import (
    CONTROLLERS,
    DEFAULT_BLOCK_STEPS,
    DEFAULT_CHECKPOINT_SECONDS,
    DEFAULT_CONTROLLER,
    OPTIMIZERS,
    PRESETS,
)
from baxter_jax.cli.common import (
    add_device_options,
    add_model_options,
    evaluator_from_args,
    key_value,
    model_option_defaults,
)
from baxter_jax.util.io import (
    dumps_strict,
    optional_new_results_dir,
    read_run,
    write_json_atomic,
)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `baxter-jax optimize`."""
    parser = subparsers.add_parser(
        "optimize",
        help="minimize the energy with ga, cmaes or multistart (results folder, resumable)",
        description="Minimize the energy over (B, C) with one method and one preset. "
        "Progress goes to stderr; --json prints one JSON object on stdout.",
    )
    add_device_options(parser)
    add_model_options(parser)
    parser.add_argument(
        "--method", choices=OPTIMIZERS, help="the optimizer (required unless --resume)"
    )
    parser.add_argument(
        "--preset", choices=PRESETS, help="the formulation (default paper, or the resumed run's)"
    )
    parser.add_argument("--seed", type=int, help="PRNG seed (default 0, or the resumed run's)")
    parser.add_argument(
        "--budget",
        type=int,
        metavar="EVALS",
        help="cap on energy evaluations (a gradient counts as one); GA and CMA-ES also get "
        "as many generations as fit. Default: the method's own budget (GA: the study's "
        "200 x 140 generations)",
    )
    parser.add_argument(
        "--option",
        type=key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field of the method's Config (repeatable), e.g. population_size=40",
    )
    parser.add_argument(
        "--penalty-weight",
        type=float,
        metavar="J",
        help="strict preset: penalty weight in J per unit of normalized violation (default 100)",
    )
    parser.add_argument(
        "--max-steps",
        type=int,
        metavar="K",
        help="stop after K steps in total (generations; multistart: blocks of iterations) "
        "without changing the run; finish it later with --resume",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        metavar="K",
        help="also save a checkpoint every K steps (default: by time only)",
    )
    parser.add_argument(
        "--checkpoint-seconds",
        type=float,
        default=DEFAULT_CHECKPOINT_SECONDS,
        metavar="S",
        help="save a checkpoint at the end of a block once S seconds have passed since the last "
        "(default %(default)s)",
    )
    parser.add_argument(
        "--block-steps",
        type=int,
        default=DEFAULT_BLOCK_STEPS,
        metavar="K",
        help="steps per dispatch to the device (default %(default)s; a block also ends at each "
        "checkpoint); the results do not depend on it",
    )
    parser.add_argument("--out", metavar="DIR", help="results folder (new)")
    parser.add_argument("--resume", metavar="DIR", help="continue the run stored in DIR")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument(
        "--objective",
        choices=("energy", "tracked"),
        default="energy",
        help="energy: the model's inverse-dynamics energy (default); tracked: the energy the "
        "robot measures under its PD controller (batched MJX rollouts; ga or cmaes, no resume)",
    )
    parser.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=DEFAULT_CONTROLLER,
        help="the controller of --objective tracked (default pd-gravity)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    # None marks a model option not given, so a resume can tell it from the stored run's value
    parser.set_defaults(handler=run, **dict.fromkeys(_MODEL_KEYS))
    return parser


# The model options as their names in config.json's "model"; None marks an option not given.
_MODEL_KEYS = {
    "backend": "backend",
    "tf": "t_final_s",
    "samples": "n_samples",
    "energy_measure": "energy_measure",
}


def _resumed_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Fill the options not given from the resumed run's config.json; refuse ones that differ."""
    stored = read_run(args.resume, "optimize")["run"]
    model = stored.get("model", {})
    if model.get("dtype") == "float64" and not args.x64:
        raise ValueError(f"the run in {args.resume} is float64: resume it with --x64")
    given = {name: getattr(args, name) for name in _MODEL_KEYS}
    if args.no_spring or args.spring_stiffness is not None:
        given["spring_stiffness"] = 0.0 if args.no_spring else args.spring_stiffness
    keys = {**_MODEL_KEYS, "spring_stiffness": "spring_stiffness_N_m"}
    differ = [
        f"--{name.replace('_', '-')} {value!r} (stored {model[keys[name]]!r})"
        for name, value in given.items()
        if value is not None and keys[name] in model and value != model[keys[name]]
    ]
    if differ:
        raise ValueError(
            f"cannot resume {args.resume} with other settings: {', '.join(differ)}; "
            "leave them out to continue the stored run"
        )
    for name, key in _MODEL_KEYS.items():
        if getattr(args, name) is None and key in model:
            setattr(args, name, model[key])
    if not args.no_spring and args.spring_stiffness is None and "spring_stiffness_N_m" in model:
        args.spring_stiffness = model["spring_stiffness_N_m"]
    for name in ("method", "preset", "seed"):
        if getattr(args, name) is None:
            setattr(args, name, stored.get(name))
    if args.budget is None:
        args.budget = stored.get("budget_evaluations")
    if args.penalty_weight is None:
        args.penalty_weight = stored.get("penalty_weight_J")
    if not args.option and stored.get("method") == args.method:
        # the stored effective config reproduces itself (budget-derived fields included)
        args.option = list(stored.get("optimizer_config", {}).items())
    return stored


def run(args: argparse.Namespace) -> int:
    """`baxter-jax optimize`: run, write the folder, print a summary or one JSON object."""
    from baxter_jax.studies.optimization import optimize
    from baxter_jax.util.info import run_info

    if args.resume is not None:
        _resumed_settings(args)
    for name, value in model_option_defaults().items():
        if getattr(args, name, None) is None and name in _MODEL_KEYS:
            setattr(args, name, value)
    if args.method is None:
        raise ValueError("--method is required (ga, cmaes or multistart) unless --resume DIR")
    method = args.method
    preset = "paper" if args.preset is None else args.preset
    seed = 0 if args.seed is None else args.seed
    if args.objective == "tracked":
        return _run_tracked(args, method, preset, seed)
    if args.penalty_weight is not None and preset != "strict" and args.resume is None:
        print(
            f"note: --penalty-weight applies to the strict preset only; ignored on '{preset}'",
            file=sys.stderr,
        )
    evaluator = evaluator_from_args(args, gradient=method == "multistart")
    folder = args.resume or args.out
    try:
        best = optimize(
            method,
            preset,
            seed,
            args.budget,
            options=dict(args.option),
            evaluator=evaluator,
            penalty_weight_J=args.penalty_weight,
            max_steps=args.max_steps,
            out_dir=args.out,
            resume_dir=args.resume,
            checkpoint_every=args.checkpoint_every,
            checkpoint_seconds=args.checkpoint_seconds,
            block_steps=args.block_steps,
            progress=not args.no_progress,
        )
    except KeyboardInterrupt:
        where = f" Continue with: baxter-jax optimize --resume {folder}" if folder else ""
        print(f"\ninterrupted; the last checkpoint is kept.{where}", file=sys.stderr)
        return 130
    # A best point whose energy or peaks are NaN/inf is no result (reported, exit 1).
    status = 0 if best["report"]["finite"] else 1
    if status:
        print(
            "error: the best point's energy or peaks are not finite (NaN or inf); it is "
            "reported as infeasible. Try --x64 or other settings",
            file=sys.stderr,
        )
    if args.json:
        print(dumps_strict({**best, **run_info()}))
        return status
    refs = best["references_J"]
    saving = (
        f" ({best['saving_percent']:.3f} % below {best['saving_vs']} "
        f"{refs[best['saving_vs']]:.6f} J)"
        if best["saving_percent"] is not None
        else " (no reference trajectory for this move)"
    )
    print(
        f"{method} on preset '{preset}', seed {seed}: best energy "
        f"{best['best_energy_J']:.6f} J{saving}"
    )
    if "paper-ga" in refs:
        print(
            f"Table 5 in this model: paper-ga {refs['paper-ga']:.6f} J, paper-gs "
            f"{refs['paper-gs']:.6f} J; beats them: {best['beats']['paper-ga']}, "
            f"{best['beats']['paper-gs']}"
        )
    print("B = " + ", ".join(f"{b:.6g}" for b in best["B"]))
    print("C = " + ", ".join(f"{c:.6g}" for c in best["C"]))
    print(
        f"feasible under strict: {best['feasible_strict']}; evaluations {best['evaluations']} "
        f"(+{best['gradient_evaluations']} gradients), {best['steps']}/{best['total_steps']} "
        f"steps, stop: {best['stop']} ({best['reason']}), {best['wall_s']:.1f} s"
    )
    if method == "multistart":
        print(f"distinct local minima: {len(best['minima'])}")
    if best["out_dir"]:
        print(f"results in {best['out_dir']}")
    return status


def _run_tracked(args: argparse.Namespace, method: str, preset: str, seed: int) -> int:
    """`optimize --objective tracked`: the measured closed-loop energy, through ask/tell."""
    from baxter_jax.energy import Task
    from baxter_jax.studies.simulation import optimize_tracked
    from baxter_jax.util.info import run_info

    if args.resume is not None:
        raise ValueError("--objective tracked runs are not checkpointed: --resume does not apply")
    with optional_new_results_dir(args.out or None) as claim:  # before any work
        best = optimize_tracked(
            method,
            preset,
            seed,
            args.budget,
            options=dict(args.option),
            controller=args.controller,
            task=Task(t_final_s=args.tf, n_samples=args.samples),
        )
        record = {**best, **run_info()}
        if claim is not None:
            write_json_atomic(claim.path / "best.json", record)
    if args.json:
        print(dumps_strict(record))
        return 0
    print(
        f"{method} on preset '{preset}', tracked under {best['controller']}: objective "
        f"{best['objective_J']:.6f} J; executed in C MuJoCo {best['measured_energy_J']:.6f} J "
        f"(model {best['model_energy_J']:.6f} J), {best['evaluations']} rollouts"
    )
    print("B = " + ", ".join(f"{b:.6g}" for b in best["B"]))
    print("C = " + ", ".join(f"{c:.6g}" for c in best["C"]))
    return 0
