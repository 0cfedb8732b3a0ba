"""`baxter-jax optimize`: one optimization into a resumable results folder."""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

from baxter_jax.cli.common import (
    add_device_options,
    add_model_options,
    evaluator_from_args,
    key_value,
    model_option_defaults,
)
from baxter_jax.problem import PRESETS
from baxter_jax.studies.optimization import METHODS, optimize
from baxter_jax.util.info import run_info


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
        "--method", choices=tuple(METHODS), help="the optimizer (required unless --resume)"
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
    parser.add_argument("--checkpoint-every", type=int, default=10, metavar="K")
    parser.add_argument("--out", metavar="DIR", help="results folder (new)")
    parser.add_argument("--resume", metavar="DIR", help="continue the run stored in DIR")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.set_defaults(handler=run)
    return parser


def _resumed_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Fill the options left at their defaults from the resumed run's config.json."""
    defaults = model_option_defaults()
    path = os.path.join(args.resume, "config.json")
    if not os.path.isfile(path):
        raise ValueError(f"cannot resume: {args.resume} holds no run (no config.json)")
    with open(path) as fh:
        stored = json.load(fh).get("run", {})
    model = stored.get("model", {})
    if model.get("dtype") == "float64" and not args.x64:
        raise ValueError(f"the run in {args.resume} is float64: resume it with --x64")
    for name, key in (
        ("backend", "backend"),
        ("tf", "t_final_s"),
        ("samples", "n_samples"),
        ("energy_measure", "energy_measure"),
    ):
        if getattr(args, name) == defaults[name] and key in model:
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
    if args.resume is not None:
        _resumed_settings(args)
    if args.method is None:
        raise ValueError("--method is required (ga, cmaes or multistart) unless --resume DIR")
    method = args.method
    preset = "paper" if args.preset is None else args.preset
    seed = 0 if args.seed is None else args.seed
    evaluator = evaluator_from_args(args)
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
        progress=not args.no_progress,
    )
    if args.json:
        print(json.dumps({**best, **run_info()}))
        return 0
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
    return 0
