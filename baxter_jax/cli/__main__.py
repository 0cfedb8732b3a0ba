"""`python -m baxter_jax.cli`: the same as the `baxter-jax` command."""

import sys

from baxter_jax.cli.app import main

sys.exit(main())
