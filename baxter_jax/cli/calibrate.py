"""`baxter-jax calibrate-spring`: fit the spring stiffness to the study's nominal energy."""

from __future__ import annotations

import argparse
from typing import Any

from baxter_jax import params
from baxter_jax.choices import BACKENDS
from baxter_jax.cli.common import add_device_options
from baxter_jax.util.io import dumps_strict


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the command."""
    cal = subparsers.add_parser(
        "calibrate-spring",
        help="fit the spring stiffness k so that E_nominal = the study's 29.771 J",
    )
    add_device_options(cal)
    cal.add_argument("--backend", choices=BACKENDS, default="mjx")
    cal.add_argument("--json", action="store_true", help="print one JSON object")
    cal.set_defaults(handler=run)
    return cal


def run(args: argparse.Namespace) -> int:
    from baxter_jax.studies.calibrate import calibrate_spring_stiffness
    from baxter_jax.util.info import run_info

    if not args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)  # the calibration is defined in float64
    result = calibrate_spring_stiffness(backend=args.backend)
    if args.json:
        print(dumps_strict({**result, **run_info()}))
        return 0
    print(
        f"E_nominal(k = 0) = {result['energy_at_k0_J']:.6f} J; target {result['target_energy_J']} J"
    )
    print("roots in [0, 2e4] N/m: " + ", ".join(f"{k:.6f}" for k in result["roots_N_m"]))
    print(
        f"smallest positive root k = {result['spring_stiffness_N_m']!r} N/m "
        f"(K_s = k a b = {result['spring_moment_Nm']:.6f} N m)"
    )
    print(
        f"re-evaluated with that k: E = {result['energy_at_k_reevaluated_J']:.12f} J "
        f"(relative error {result['relative_error']:.2e})"
    )
    print(f"params.py holds k = {params.SPRING_STIFFNESS_N_M!r} N/m")
    return 0
