"""`baxter-jax evaluate`: energy, peaks and constraints of one coefficient set."""

from __future__ import annotations

import argparse
import sys
import warnings
from typing import Any

import numpy as np

from baxter_jax import params
from baxter_jax.cli.common import (
    add_device_options,
    add_model_options,
    seven_floats,
    spring_stiffness,
)
from baxter_jax.util.io import dumps_strict


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the command."""
    ev = subparsers.add_parser(
        "evaluate", help="energy, peaks and constraints of one set of coefficients"
    )
    add_device_options(ev)
    add_model_options(ev)
    ev.add_argument(
        "--coeffs",
        choices=tuple(params.COEFFICIENT_SETS),
        default="nominal",
        help="a named set: the study's nominal (Table 4) or its optima (Table 5)",
    )
    ev.add_argument("--B", type=seven_floats, metavar="b1,...,b7", help="explicit B (needs --C)")
    ev.add_argument("--C", type=seven_floats, metavar="c1,...,c7", help="explicit C (needs --B)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(handler=run)
    return ev


def run(args: argparse.Namespace) -> int:
    from baxter_jax.energy import Evaluator, Task
    from baxter_jax.studies.common import MAX_ANGLE_STEP_DEG, check_memory, evaluate_record
    from baxter_jax.util.info import run_info

    if (args.B is None) != (args.C is None):
        raise ValueError("--B and --C go together (7 values each)")
    name = "explicit" if args.B is not None else args.coeffs
    B, C = (
        np.array(v)
        for v in ((args.B, args.C) if args.B is not None else params.COEFFICIENT_SETS[args.coeffs])
    )
    check_memory(args.backend, args.samples)
    ev = Evaluator(
        Task(t_final_s=args.tf, n_samples=args.samples),
        params.ArmParams().replace(spring_stiffness=spring_stiffness(args)),
        backend=args.backend,
        dtype="float64" if args.x64 else "float32",
        energy_measure=args.energy_measure,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reported below, once, in the output's own format
        r = ev.evaluate(B, C)
    out = {**evaluate_record(ev, B, C, name, report=r), **run_info()}
    violations = out["bounds_violations"]
    # A non-finite result (e.g. C so large that t^C overflows float32) is no number to report.
    status = 0 if out["finite"] else 1
    if not out["time_grid_ok"]:
        print(
            f"warning: the time grid does not resolve this move: a joint moves "
            f"{out['largest_angle_step_deg']:.1f} deg between consecutive samples (at most "
            f"{MAX_ANGLE_STEP_DEG:g} deg resolves it; {ev.task.n_samples} samples over "
            f"{ev.task.t_final_s:g} s); the energy and peaks are not meaningful, use more "
            "--samples or a shorter --tf",
            file=sys.stderr,
        )
    if args.json:
        print(dumps_strict(out))
        return status
    print(
        f"Baxter left arm, coefficients '{name}', {ev.backend} backend, {ev.dtype}, "
        f"t_f = {ev.task.t_final_s:g} s, {ev.task.n_samples} samples, "
        f"spring k = {ev.arm.spring_stiffness:.6g} N/m, device {out['device']['device_kind']}"
    )
    header = (
        f"{'joint':<6}{'B':>9}{'C':>8}{'E (J)':>10}{'|tau| max':>11}{'limit':>7}"
        f"{'|qd| max':>10}{'limit':>7}{'arrival':>9}"
    )
    print(header)
    print(f"{'':<6}{'':>9}{'':>8}{'':>10}{'(N m)':>11}{'':>7}{'(rad/s)':>10}{'':>7}{'(deg)':>9}")
    for j, joint in enumerate(params.JOINT_NAMES):
        print(
            f"{joint:<6}{B[j]:>9.5f}{C[j]:>8.4f}{r.energy_per_joint_J[j]:>10.4f}"
            f"{r.peak_abs_torque_Nm[j]:>11.3f}{params.TORQUE_LIMIT_NM[j]:>7.0f}"
            f"{r.peak_abs_velocity_rad_s[j]:>10.3f}{params.VELOCITY_LIMIT_RAD_S[j]:>7.1f}"
            f"{r.arrival_error_deg[j]:>9.4f}"
        )
    ok = lambda flag: "ok" if flag else "VIOLATED"
    if not out["finite"]:
        print(
            f"error: the result is not finite (NaN or inf) in {ev.dtype}; try --x64",
            file=sys.stderr,
        )
        return status
    print(f"total energy: {out['energy_J']:.6f} J")
    print(
        f"torque limits {ok(out['torque_limit_ok'])}, velocity limits {ok(out['velocity_limit_ok'])}, "
        f"arrival within {params.ARRIVAL_TOLERANCE_DEG} deg {ok(out['arrival_ok'])}"
    )
    if violations:
        print("note: outside the study's bounds (Eqs. 11-15): " + "; ".join(violations))
    return 0
