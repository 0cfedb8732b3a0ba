"""The `baxter-jax` command line: one module per command, each with add_parser and run."""

from __future__ import annotations

import argparse
import importlib
import sys

from baxter_jax.cli.common import EXIT_USAGE, setup_jax

# The command modules of this package, in the order of `baxter-jax --help`.
COMMANDS: tuple[str, ...] = (
    "reproduce",
    "evaluate",
    "optimize",
    "sensitivity",
    "stepsize",
    "simulate",
    "calibrate",
    "identify",
    "model",
    "bench",
    "learn",
)


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command."""
    parser = argparse.ArgumentParser(
        prog="baxter-jax",
        description="Energy of S-curve joint trajectories of the Baxter arm (JAX + MuJoCo MJX).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"baxter_jax.cli.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse argv, set up JAX, run the command; a ValueError is a usage error (exit 2)."""
    args = build_parser().parse_args(argv)
    try:
        if hasattr(args, "device"):
            setup_jax(args)
        return args.handler(args)
    except (
        ValueError
    ) as err:  # bad values found past argument parsing (e.g. an endpoint out of range)
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
