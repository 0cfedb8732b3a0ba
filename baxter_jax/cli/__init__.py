"""The `baxter-jax` command line (the only layer that knows about argv)."""

from baxter_jax.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
