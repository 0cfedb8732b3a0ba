"""`baxter-jax reproduce` (the study end to end) and `baxter-jax run FILE` (any experiment TOML)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from baxter_jax.cli.common import add_device_options


def _setup_cache() -> None:
    """JAX's persistent compilation cache: a rerun (or a resumed run) skips most compiling."""
    import jax

    cache = os.environ.get("BAXTER_JAX_CACHE", str(Path.home() / ".cache" / "baxter_jax" / "jax"))
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _default_out(name: str) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return Path("results") / f"{name}-{stamp}"


def _common_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", metavar="DIR", help="results folder (new; default results/NAME-DATE)"
    )
    parser.add_argument("--resume", metavar="DIR", help="continue the interrupted run in DIR")
    parser.add_argument("--quick", action="store_true", help="the same pipeline on small budgets")
    parser.add_argument("--quiet", action="store_true", help="no progress or stage summaries")


def add_parser(subparsers: Any) -> None:
    """Add `reproduce` and `run` to the `baxter-jax` subcommands."""
    rep = subparsers.add_parser(
        "reproduce",
        help="the whole study end to end: evaluation, optimizers, sensitivity, step size, report",
        description="Reproduce the study: nominal evaluation, GA, CMA-ES and multistart on the "
        "paper, paper-t5 and strict presets (3 seeds), sensitivity, step-size study, exported "
        "trajectories, plots and report.md (see experiments/reproduce.toml).",
    )
    add_device_options(rep)
    _common_options(rep)
    rep.set_defaults(handler=_run_command, config=None, share_device=True)
    run = subparsers.add_parser(
        "run",
        help="run an experiment config (TOML, e.g. experiments/strict.toml)",
        description="Run the experiment described by a TOML file (see experiments/).",
    )
    run.add_argument("config", metavar="FILE", help="experiment TOML file")
    add_device_options(run)
    _common_options(run)
    run.set_defaults(handler=_run_command, share_device=True)


def _run_command(args: argparse.Namespace) -> int:
    import jax

    from baxter_jax.pipeline.experiment import Experiment, load
    from baxter_jax.pipeline.runner import run_experiment

    jax.config.update("jax_enable_x64", True)
    _setup_cache()
    experiment = Experiment() if args.config is None else load(args.config)
    if args.quick:
        experiment = experiment.quick()
    if args.resume:
        if args.out and Path(args.out).resolve() != Path(args.resume).resolve():
            raise ValueError(f"--out {args.out} and --resume {args.resume} must be the same folder")
        out, resume = Path(args.resume), True
    else:
        out, resume = Path(args.out) if args.out else _default_out(experiment.name), False
    progress = not args.quiet
    if progress:
        d = jax.devices()
        print(
            f"{experiment.name}: results in {out} ({len(d)} x {d[0].device_kind}, {jax.default_backend()})",
            file=sys.stderr,
        )
    try:
        run_experiment(experiment, out, resume=resume, progress=progress)
    except KeyboardInterrupt:
        print(
            f"\ninterrupted; finished work is kept. Continue with: baxter-jax "
            f"{'reproduce' if args.config is None else 'run ' + args.config}"
            f"{' --quick' if args.quick else ''} --resume {out}",
            file=sys.stderr,
        )
        return 130
    print(out / "report.md")
    return 0
