"""util/compilation: XLA compilations counted, persistent-cache hits told apart from them."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

# A fresh process with its own persistent cache: the first run compiles, the second (after
# clearing the in-memory caches) reads every program from the cache and compiles nothing.
PROBE = textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from baxter_jax.util.compilation import count_compilations

    def f(x):
        return jnp.sin(x) @ x.T + 1.0

    x = jnp.ones((3, 3))
    out = []
    for _ in range(2):
        with count_compilations() as seen:
            jax.jit(f)(x).block_until_ready()
            jax.jit(f)(x).block_until_ready()  # the in-memory cache: nothing new
        out.append(seen.as_dict())
        jax.clear_caches()
    print(json.dumps(out))
    """
)


def test_compilations_and_cache_hits_are_counted_apart(tmp_path):
    done = subprocess.run(
        [sys.executable, "-c", PROBE, str(tmp_path / "cache")],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    first, second = json.loads(done.stdout.strip().splitlines()[-1])
    assert first["compilations"] == 1 and first["cache_hits"] == 0 and first["compile_s"] > 0
    assert second["compilations"] == 0 and second["cache_hits"] == 1 and second["compile_s"] == 0
