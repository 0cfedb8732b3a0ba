"""`baxter-jax stepsize`: the finite-difference step-size study of the multistart solver."""

from __future__ import annotations

import argparse
from typing import Any

from baxter_jax.choices import PRESETS
from baxter_jax.cli.common import (
    add_device_options,
    add_model_options,
    evaluator_from_args,
    int_at_least,
    key_value,
    options_record,
)

# the parser's defaults; studies/stepsize.py imports JAX only inside its functions
from baxter_jax.studies.stepsize import (
    DEFAULT_MAX_ITERATIONS,
    DEFAULT_N_STARTS,
    DEFAULT_STEPS,
    parse_steps,
)
from baxter_jax.util.io import dumps_strict, optional_new_results_dir


def _steps_arg(text: str) -> tuple[float, ...]:
    try:
        return parse_steps(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `baxter-jax stepsize`."""
    p = subparsers.add_parser(
        "stepsize",
        help="finite-difference step-size study of the multistart solver (float64)",
        description="Run the multistart local solver with forward-difference gradients at each "
        "step h (fmincon's convention, same start points) and with exact autodiff gradients; "
        "report iterations, evaluations, final energy and wall time per step. Always float64.",
    )
    add_device_options(p)
    add_model_options(p)
    p.add_argument(
        "--steps",
        type=_steps_arg,
        default=DEFAULT_STEPS,
        metavar="H1,H2,...",
        help="comma-separated steps in (0, 1) (default 1e-8,1e-7,...,1e-2)",
    )
    p.add_argument("--preset", choices=PRESETS, default="paper", help="the formulation")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="PRNG seed (default 0)")
    p.add_argument(
        "--n-starts",
        type=int_at_least(1),
        default=DEFAULT_N_STARTS,
        metavar="N",
        help=f"local searches (default {DEFAULT_N_STARTS})",
    )
    p.add_argument(
        "--max-iterations",
        type=int_at_least(1),
        default=DEFAULT_MAX_ITERATIONS,
        metavar="K",
        help=f"iterations per local search (default {DEFAULT_MAX_ITERATIONS})",
    )
    p.add_argument(
        "--option",
        type=key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override another multistart Config field (repeatable), e.g. n_sobol=64",
    )
    p.add_argument("--out", metavar="DIR", help="write results.json, results.csv, config.json, PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)
    return p


def run(args: argparse.Namespace) -> int:
    """`baxter-jax stepsize`: run the study, write the folder, print the table or JSON."""
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)  # the study is defined in float64
    with optional_new_results_dir(args.out or None):  # refused before any work
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from baxter_jax.studies.common import check_time_grid
    from baxter_jax.studies.stepsize import format_table, stepsize_study, write_outputs
    from baxter_jax.util.info import run_info

    evaluator = evaluator_from_args(args, dtype="float64", gradient=True)
    check_time_grid(evaluator)
    rec = stepsize_study(
        args.steps,
        preset=args.preset,
        seed=args.seed,
        n_starts=args.n_starts,
        max_iterations=args.max_iterations,
        evaluator=evaluator,
        options=dict(args.option),
        progress=not args.no_progress,
    )
    if args.out:
        options = options_record(args)
        write_outputs(
            args.out,
            rec,
            {"options": options, "config": rec["config"], "model": rec["model"], **run_info()},
        )
    if args.json:
        print(dumps_strict({**rec, **run_info()}))
        return 0
    print(
        f"step-size study, preset '{rec['preset']}', seed {rec['seed']}, "
        f"{rec['config']['n_starts']} starts x {rec['config']['max_iterations']} iterations, "
        f"{rec['model']['backend']} {rec['model']['dtype']}, {rec['wall_s']:.1f} s "
        f"(compile {rec['compile_s']:.1f} s)"
    )
    print(format_table(rec))
    print(rec["text"])
    if args.out:
        print(f"results written to {args.out}")
    return 0
