"""`python -m benchmarks [options]` is `baxter-jax bench [options]` (see benchmarks/README.md)."""

import sys

from baxter_jax.cli import main

sys.exit(main(["bench", *sys.argv[1:]]))
