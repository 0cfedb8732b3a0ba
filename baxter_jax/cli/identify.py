"""`baxter-jax identify`: which model parameters explain the study's published energies."""

from __future__ import annotations

import argparse
import json
from typing import Any

from baxter_jax import params
from baxter_jax.cli.common import add_device_options, int_at_least


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the command."""
    p = subparsers.add_parser(
        "identify",
        help="identify armature, damping, masses, COMs, spring from the study's three energies",
    )
    add_device_options(p)
    # the families are named in studies/identify.py, which imports JAX: run() resolves the default
    p.add_argument(
        "--families", help="comma-separated families (default all; see docs/identification.md)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="a new results folder")
    p.add_argument("--samples", type=int_at_least(2), default=params.N_SAMPLES, metavar="N")
    p.add_argument("--starts", type=int_at_least(1), default=8, help="multistart size per family")
    p.add_argument("--iterations", type=int_at_least(1), default=60, help="Levenberg-Marquardt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--sobol-n",
        type=int_at_least(0),
        default=256,
        metavar="N",
        help="Sobol' base rows of the sensitivity (0: skip it)",
    )
    p.add_argument(
        "--headline-budget",
        type=int_at_least(0),
        default=0,
        metavar="EVALS",
        help="re-run the paper-t5 optimization (CMA-ES) in the closest fit (0: skip)",
    )
    p.add_argument("--json", action="store_true", help="print identified.json's list")
    p.set_defaults(handler=run)
    return p


def run(args: argparse.Namespace) -> int:
    import jax

    from baxter_jax.studies.identify import FAMILIES, run_identification

    if args.families is None:
        families = list(FAMILIES)
    else:
        families = [f.strip() for f in args.families.split(",") if f.strip()]
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"--families: unknown {unknown}; expected some of {tuple(FAMILIES)}")
    if not args.x64:
        jax.config.update("jax_enable_x64", True)  # the identification is defined in float64
    out = run_identification(
        args.out,
        families,
        n_samples=args.samples,
        n_starts=args.starts,
        n_iterations=args.iterations,
        seed=args.seed,
        sobol_n=args.sobol_n,
        headline=args.headline_budget > 0,
        headline_budget=args.headline_budget,
    )
    if args.json:
        print(json.dumps(out["identified"]))
        return 0
    print("\n".join(out["section"]))
    print(f"\nwrote {out['dir']}")
    return 0
