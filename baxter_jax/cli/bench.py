"""`baxter-jax bench`: the throughput benchmark (see benchmarks/README.md)."""

from __future__ import annotations

import argparse
from typing import Any

from baxter_jax.choices import BACKENDS
from baxter_jax.cli.common import add_device_options, int_at_least


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the command."""
    bench = subparsers.add_parser("bench", help="throughput benchmark (see benchmarks/README.md)")
    add_device_options(bench)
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
    bench.add_argument(
        "--backends", default="rnea,mjx", help=f"comma-separated, some of {','.join(BACKENDS)}"
    )
    bench.add_argument("--grad-mode", choices=("reverse", "forward"), default="reverse")
    bench.add_argument("--chunk-size", type=int_at_least(1), help="candidates per energy chunk")
    bench.add_argument(
        "--grad-chunk-size", type=int_at_least(1), help="candidates per value+gradient chunk"
    )
    bench.add_argument(
        "--baseline-trajectories",
        type=int_at_least(1),
        default=20,
        help="trajectories timed for the C MuJoCo mj_inverse loop (default 20)",
    )
    bench.add_argument("--out", default="benchmarks/results", help="folder for the JSON record")
    bench.set_defaults(handler=run)
    return bench


def _counts(text: str, option: str, *, required: bool) -> list[int]:
    """Comma-separated positive integers (batch sizes); ``required``: at least one."""
    try:
        values = [int(b) for b in text.split(",") if b.strip()]
    except ValueError:
        raise ValueError(f"batch sizes must be comma-separated integers, got {text!r}") from None
    if any(v < 1 for v in values):
        raise ValueError(f"batch sizes must be >= 1, got {text!r}")
    if required and not values:
        raise ValueError(f"{option} needs at least one batch size, got {text!r}")
    return values


def run(args: argparse.Namespace) -> int:
    from baxter_jax.studies.bench import run_benchmark

    backends = [b.strip() for b in args.backends.split(",")]
    unknown = sorted(set(backends) - set(BACKENDS))
    if unknown:
        raise ValueError(f"unknown backend(s) {unknown}; expected some of {', '.join(BACKENDS)}")
    run_benchmark(
        batches=_counts(args.batches, "--batches", required=True),
        grad_batches=_counts(args.grad_batches, "--grad-batches", required=False),
        backends=backends,
        dtype="float64" if args.x64 else "float32",
        chunk_size=args.chunk_size,
        grad_chunk_size=args.grad_chunk_size,
        grad_mode=args.grad_mode,
        baseline_trajectories=args.baseline_trajectories,
        out_dir=args.out,
    )
    return 0
