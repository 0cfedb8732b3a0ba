"""What every `baxter-jax` command shares: argument types, the device and model options, JAX setup."""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Callable
from typing import Any

from baxter_jax import params
from baxter_jax.choices import BACKENDS, ENERGY_MEASURES

EXIT_USAGE = 2


def seven_floats(text: str) -> tuple[float, ...]:
    """argparse type: 7 comma-separated finite numbers (one per joint)."""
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


def float_above(minimum: float, *, inclusive: bool) -> Callable[[str], float]:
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


positive_float = float_above(0.0, inclusive=False)
nonnegative_float = float_above(0.0, inclusive=True)


def int_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= minimum."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


def key_value(text: str) -> tuple[str, Any]:
    """argparse type: KEY=VALUE, the value read as JSON when it parses (numbers, lists), else text."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return name.strip(), parsed


def add_device_options(parser: argparse.ArgumentParser) -> None:
    """--device and --x64, which :func:`setup_jax` applies before any command runs."""
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "gpu"),
        default="auto",
        help="where JAX runs (auto: a GPU when one is visible)",
    )
    parser.add_argument("--x64", action="store_true", help="float64 throughout (default float32)")


def add_model_options(parser: argparse.ArgumentParser) -> None:
    """The model and task options: backend, t_f, samples, spring, energy measure."""
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="rnea",
        help="inverse dynamics: the fused Newton-Euler 'rnea' (fast, default), MuJoCo MJX "
        "(the reference), the study's Lagrangian route, or 'rnea-pallas' (rnea's report as one "
        "GPU kernel)",
    )
    parser.add_argument(
        "--tf",
        type=positive_float,
        default=params.T_FINAL_S,
        metavar="S",
        help=f"duration t_f in s (default {params.T_FINAL_S})",
    )
    parser.add_argument(
        "--samples",
        type=int_at_least(2),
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
        type=nonnegative_float,
        metavar="K",
        help=f"spring stiffness in N/m (default {params.SPRING_STIFFNESS_N_M:.6g}, "
        "calibrated; geometry a, b unchanged)",
    )
    parser.add_argument(
        "--energy-measure",
        choices=ENERGY_MEASURES,
        default="abs",
        help="abs: sum of |tau qd| (the study's); positive: positive work only",
    )


def model_option_defaults() -> dict[str, Any]:
    """The defaults of :func:`add_model_options` (to tell explicit options from defaults)."""
    parser = argparse.ArgumentParser()
    add_model_options(parser)
    return vars(parser.parse_args([]))


def spring_stiffness(args: argparse.Namespace) -> float:
    """The spring stiffness (N/m) that --no-spring / --spring-stiffness ask for."""
    if args.no_spring:
        return 0.0
    if args.spring_stiffness is not None:
        return float(args.spring_stiffness)
    return params.SPRING_STIFFNESS_N_M


def evaluator_from_args(
    args: argparse.Namespace, dtype: str | None = None, *, gradient: bool = False
):
    """The (cached) Evaluator of the model options; dtype default: float64 with --x64.

    Refuses, before building it, a sample count whose chunks do not fit in memory (``gradient``:
    the command also takes gradients).
    """
    from baxter_jax.studies.common import check_memory, evaluator_for

    check_memory(args.backend, args.samples, gradient)
    return evaluator_for(
        backend=args.backend,
        dtype=dtype or ("float64" if args.x64 else "float32"),
        t_final_s=args.tf,
        n_samples=args.samples,
        spring_stiffness=spring_stiffness(args),
        energy_measure=args.energy_measure,
    )


def setup_jax(args: argparse.Namespace) -> None:
    """Platform and precision must be set before JAX touches a device."""
    import jax

    if getattr(args, "share_device", False):
        # the run's stages share the device from processes of their own (pipeline/schedule.py):
        # none may take 75 % of a GPU's memory at its start, as JAX does by default
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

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


def options_record(args: argparse.Namespace) -> dict[str, Any]:
    """The parsed options of a command as plain data (for config.json)."""
    return {k: v for k, v in vars(args).items() if k != "handler" and not callable(v)}
