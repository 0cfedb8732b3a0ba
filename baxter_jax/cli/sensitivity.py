"""`baxter-jax sensitivity`: exact-gradient DGSM or Sobol' indices of the energy (or Ishigami)."""

from __future__ import annotations

import argparse
from typing import Any

from baxter_jax.choices import (
    BACKENDS,
    PRESETS,
    SENSITIVITY_FUNCTIONS,
    SENSITIVITY_METHODS,
    SENSITIVITY_SAMPLINGS,
)
from baxter_jax.cli.common import add_device_options, options_record
from baxter_jax.util.io import dumps_strict, optional_new_results_dir


def _sample_count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an integer base sample size N >= 2, got {text!r}"
        ) from None
    if value < 2:
        raise argparse.ArgumentTypeError(f"expected an integer N >= 2, got {value}")
    return value


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `baxter-jax sensitivity` on the CLI's subparsers; returns its parser."""
    p = subparsers.add_parser(
        "sensitivity",
        help="global sensitivity of the energy: exact-gradient DGSM or Sobol' indices",
        description=(
            "Global sensitivity of the trajectory energy E over a preset's box of the 14 variables "
            "B_s0..B_w2, C_s0..C_w2: exact-gradient statistics and DGSM (--method gradient, N gradient "
            "evaluations) or first-order and total Sobol' indices with bootstrap CIs "
            "(--method sobol, N (d + 2) evaluations). --function ishigami is a self-check."
        ),
    )
    add_device_options(p)
    p.add_argument(
        "--method", choices=SENSITIVITY_METHODS, required=True, help="gradient (DGSM) or sobol"
    )
    p.add_argument(
        "--samples",
        type=_sample_count,
        required=True,
        metavar="N",
        help="base sample size N (a power of 2 recommended); Sobol' costs N (d + 2) evaluations",
    )
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help="the box of the variables (default paper; energy only)",
    )
    p.add_argument(
        "--function",
        choices=SENSITIVITY_FUNCTIONS,
        default="energy",
        help="energy (default) or ishigami",
    )
    p.add_argument(
        "--sampling",
        choices=SENSITIVITY_SAMPLINGS,
        default="sobol",
        help="points of --method gradient: scrambled Sobol' (default) or uniform (the study's)",
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="rnea",
        help="inverse dynamics of the energy: rnea (fast, default), mjx (the reference) or lagrange",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the sample (default 0)")
    p.add_argument(
        "--n-bootstrap",
        type=_sample_count,
        default=100,
        metavar="K",
        help="bootstrap resamples of the 95 %% CIs (default 100)",
    )
    p.add_argument(
        "--out", metavar="DIR", help="write results.json, results.csv, config.json, PNGs"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run `baxter-jax sensitivity` (after the CLI has set up JAX's device and precision)."""
    with optional_new_results_dir(args.out or None):  # refused before any work
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from baxter_jax.studies.common import evaluator_for
    from baxter_jax.studies.sensitivity import format_summary, run_sensitivity, write_outputs
    from baxter_jax.util.info import run_info

    evaluator = None
    if args.function == "energy":
        args.preset = args.preset or "paper"  # the default box, recorded in config.json
        evaluator = evaluator_for(backend=args.backend)
    result, rec = run_sensitivity(
        args.function,
        args.method,
        args.samples,
        preset=args.preset,
        sampling=args.sampling,
        seed=args.seed,
        n_bootstrap=args.n_bootstrap,
        evaluator=evaluator,
        progress=True,
    )
    if args.out:
        config = {"options": options_record(args), "evaluator": rec.get("evaluator"), **run_info()}
        write_outputs(args.out, rec, result, config)
    if args.json:
        print(dumps_strict(rec))
        return 0
    print(format_summary(rec))
    if args.out:
        print(f"results written to {args.out}")
    return 0
