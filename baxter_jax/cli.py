"""The `baxter-jax` command line: reproduce, run, evaluate, optimize, sensitivity, stepsize, bench..."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import warnings

import numpy as np

from . import params
from .dynamics import BACKENDS

EXIT_USAGE = 2
# Subcommands that live in their own module: each has add_parser(subparsers, common) and
# run(args) -> int; `common(parser)` adds the shared --device/--x64 options.
COMMAND_MODULES: tuple[str, ...] = ("sensitivity_cli", "optimize", "stepsize", "simulate_cli")


def _seven_floats(text: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 7 comma-separated numbers, got {text!r}"
        ) from None
    if len(values) != params.N_JOINTS:
        raise argparse.ArgumentTypeError(
            f"expected 7 comma-separated numbers (one per joint), got {len(values)} in {text!r}"
        )
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"values must be finite numbers, got {text!r}")
    return values


def _float_above(minimum: float, *, inclusive: bool):
    """argparse type: a finite number > minimum (>= with inclusive)."""
    relation = ">=" if inclusive else ">"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(value) and (value >= minimum if inclusive else value > minimum)):
            raise argparse.ArgumentTypeError(
                f"expected a finite number {relation} {minimum:g}, got {text!r}"
            )
        return value

    return parse


_positive_float = _float_above(0.0, inclusive=False)
_nonnegative_float = _float_above(0.0, inclusive=True)


def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "gpu"),
        default="auto",
        help="where JAX runs (auto: a GPU when one is visible)",
    )
    parser.add_argument("--x64", action="store_true", help="float64 throughout (default float32)")


def _model_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="rnea",
        help="inverse dynamics: the fused Newton-Euler 'rnea' (fast, default), MuJoCo MJX "
        "(the reference) or the study's Lagrangian route",
    )
    parser.add_argument(
        "--tf",
        type=_positive_float,
        default=params.T_FINAL_S,
        metavar="S",
        help=f"duration t_f in s (default {params.T_FINAL_S})",
    )
    parser.add_argument(
        "--samples",
        type=_int_at_least(2),
        default=params.N_SAMPLES,
        metavar="N",
        help=f"uniform time samples incl. both ends (default {params.N_SAMPLES})",
    )
    spring = parser.add_mutually_exclusive_group()
    spring.add_argument(
        "--no-spring", action="store_true", help="remove the S1 counterbalance spring"
    )
    spring.add_argument(
        "--spring-stiffness",
        type=_nonnegative_float,
        metavar="K",
        help=f"spring stiffness in N/m (default {params.SPRING_STIFFNESS_N_M:.6g}, "
        "calibrated; geometry a, b unchanged)",
    )
    parser.add_argument(
        "--energy-measure",
        choices=("abs", "positive"),
        default="abs",
        help="abs: sum of |tau qd| (the study's); positive: positive work only",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="baxter-jax",
        description="Energy of S-curve joint trajectories of the Baxter arm (JAX + MuJoCo MJX).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    ev = sub.add_parser("evaluate", help="energy, peaks and constraints of one set of coefficients")
    _common(ev)
    _model_options(ev)
    ev.add_argument(
        "--coeffs",
        choices=tuple(params.COEFFICIENT_SETS),
        default="nominal",
        help="a named set: the study's nominal (Table 4) or its optima (Table 5)",
    )
    ev.add_argument("--B", type=_seven_floats, metavar="b1,...,b7", help="explicit B (needs --C)")
    ev.add_argument("--C", type=_seven_floats, metavar="c1,...,c7", help="explicit C (needs --B)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")

    cal = sub.add_parser(
        "calibrate-spring",
        help="fit the spring stiffness k so that E_nominal = the study's 29.771 J",
    )
    _common(cal)
    cal.add_argument("--backend", choices=BACKENDS, default="mjx")
    cal.add_argument("--json", action="store_true", help="print one JSON object")

    mod = sub.add_parser("model", help="print, write or check the MJCF model")
    mod.add_argument("--write", action="store_true", help="regenerate assets/baxter_arm.xml")
    mod.add_argument(
        "--check",
        action="store_true",
        help="exit 1 if assets/baxter_arm.xml differs from what the generator writes",
    )

    bench = sub.add_parser("bench", help="throughput benchmark (see benchmarks/README.md)")
    _common(bench)
    bench.add_argument(
        "--batches",
        default="1,1000,10000,100000",
        help="comma-separated candidate counts (default 1,1000,10000,100000)",
    )
    bench.add_argument(
        "--grad-batches",
        default="",
        help="comma-separated candidate counts for value+gradient rows (default none)",
    )
    bench.add_argument("--backends", default="rnea,mjx", help="comma-separated: rnea,mjx,lagrange")
    bench.add_argument("--grad-mode", choices=("reverse", "forward"), default="reverse")
    bench.add_argument("--chunk-size", type=_int_at_least(1), help="candidates per energy chunk")
    bench.add_argument(
        "--grad-chunk-size", type=_int_at_least(1), help="candidates per value+gradient chunk"
    )
    bench.add_argument(
        "--baseline-trajectories",
        type=_int_at_least(1),
        default=20,
        help="trajectories timed for the C MuJoCo mj_inverse loop (default 20)",
    )
    bench.add_argument("--out", default="benchmarks/results", help="folder for the JSON record")
    for name in COMMAND_MODULES:
        module = importlib.import_module(f".{name}", __package__)
        module.add_parser(sub, _common).set_defaults(handler=module.run)
    from .reproduce import add_parsers

    add_parsers(sub, _common)
    return parser


def _setup_jax(args: argparse.Namespace) -> None:
    """Platform and precision must be set before JAX touches a device."""
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    if args.device == "cpu":
        jax.config.update("jax_platforms", "cpu")
    elif args.device == "gpu":
        try:
            jax.devices("gpu")
        except RuntimeError:
            raise ValueError("--device gpu, but JAX sees no GPU (install jax[cuda12])") from None
        jax.config.update("jax_platforms", "cuda,gpu")


def _arm(args: argparse.Namespace):
    arm = params.ArmParams()
    if args.no_spring:
        return arm.replace(spring_stiffness=0.0)
    if args.spring_stiffness is not None:
        return arm.replace(spring_stiffness=args.spring_stiffness)
    return arm


def _evaluate(args: argparse.Namespace) -> int:
    from .energy import Evaluator, Task, bounds_violations
    from .info import run_info

    if (args.B is None) != (args.C is None):
        raise ValueError("--B and --C go together (7 values each)")
    name = "explicit" if args.B is not None else args.coeffs
    B, C = (
        np.array(v)
        for v in ((args.B, args.C) if args.B is not None else params.COEFFICIENT_SETS[args.coeffs])
    )
    ev = Evaluator(
        Task(t_final_s=args.tf, n_samples=args.samples),
        _arm(args),
        backend=args.backend,
        dtype="float64" if args.x64 else "float32",
        energy_measure=args.energy_measure,
    )
    violations = bounds_violations(B, C)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reported below, once, in the output's own format
        r = ev.evaluate(B, C)
    out = {
        "coefficients": name,
        "B": B.tolist(),
        "C": C.tolist(),
        "energy_J": float(r.energy_J),
        "energy_per_joint_J": r.energy_per_joint_J.tolist(),
        "peak_abs_torque_Nm": r.peak_abs_torque_Nm.tolist(),
        "peak_abs_velocity_rad_s": r.peak_abs_velocity_rad_s.tolist(),
        "arrival_error_deg": r.arrival_error_deg.tolist(),
        "torque_limit_ok": bool(r.torque_limit_ok),
        "velocity_limit_ok": bool(r.velocity_limit_ok),
        "arrival_ok": bool(r.arrival_ok),
        "within_paper_bounds": not violations,
        "bounds_violations": violations,
        "settings": ev.settings(),
        **run_info(),
    }
    if args.json:
        print(json.dumps(out))
        return 0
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
    print(f"total energy: {out['energy_J']:.6f} J")
    print(
        f"torque limits {ok(out['torque_limit_ok'])}, velocity limits {ok(out['velocity_limit_ok'])}, "
        f"arrival within {params.ARRIVAL_TOLERANCE_DEG} deg {ok(out['arrival_ok'])}"
    )
    if violations:
        print("note: outside the study's bounds (Eqs. 11-15): " + "; ".join(violations))
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from .calibrate import calibrate_spring_stiffness
    from .info import run_info

    if not args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)  # the calibration is defined in float64
    result = calibrate_spring_stiffness(backend=args.backend)
    if args.json:
        print(json.dumps({**result, **run_info()}))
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


def _model(args: argparse.Namespace) -> int:
    from .model import ASSET_PATH, mjcf_xml, write_asset

    if args.write:
        print(write_asset())
        return 0
    if args.check:
        same = ASSET_PATH.exists() and ASSET_PATH.read_text() == mjcf_xml()
        print(
            f"{ASSET_PATH}: {'up to date' if same else 'DIFFERS from the generator (run: baxter-jax model --write)'}"
        )
        return 0 if same else 1
    sys.stdout.write(mjcf_xml())
    return 0


def _counts(text: str) -> list[int]:
    """Comma-separated positive integers (batch sizes)."""
    try:
        values = [int(b) for b in text.split(",") if b.strip()]
    except ValueError:
        raise ValueError(f"batch sizes must be comma-separated integers, got {text!r}") from None
    if any(v < 1 for v in values):
        raise ValueError(f"batch sizes must be >= 1, got {text!r}")
    return values


def _bench(args: argparse.Namespace) -> int:
    from .bench import run_benchmark

    backends = [b.strip() for b in args.backends.split(",")]
    unknown = sorted(set(backends) - {"mjx", "rnea", "lagrange"})
    if unknown:
        raise ValueError(f"unknown backend(s) {unknown}; expected some of rnea, mjx, lagrange")
    run_benchmark(
        batches=_counts(args.batches),
        grad_batches=_counts(args.grad_batches),
        backends=backends,
        dtype="float64" if args.x64 else "float32",
        chunk_size=args.chunk_size,
        grad_chunk_size=args.grad_chunk_size,
        grad_mode=args.grad_mode,
        baseline_trajectories=args.baseline_trajectories,
        out_dir=args.out,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {
        "evaluate": _evaluate,
        "calibrate-spring": _calibrate,
        "model": _model,
        "bench": _bench,
    }
    try:
        if hasattr(args, "device"):
            _setup_jax(args)
        return (getattr(args, "handler", None) or handlers[args.command])(args)
    except (
        ValueError
    ) as err:  # bad values found past argument parsing (e.g. an endpoint out of range)
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
