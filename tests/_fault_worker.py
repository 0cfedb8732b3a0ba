"""One tiny optimization into a folder, killed (os._exit) at its k-th atomic write: test_faults.py.

usage: python _fault_worker.py OUT K MODE
K = 0: no kill; prints {"writes": n, "paths": [...], ...} (the write points of an uninterrupted
run and the file, relative to OUT, that each one writes).
MODE 'before': the k-th write's temp file is half written, then the process dies (before the
rename); 'after': the k-th file is written and renamed, then the process dies.
"""

import json
import os
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
if os.environ.get("FAULT_JAX_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["FAULT_JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

from baxter_jax.optim import base
from baxter_jax.util import io as uio

# The run every test of test_faults.py compares with (keep in step with RUN there).
RUN = {
    "method": "ga",
    "preset": "paper",
    "seed": 3,
    "budget": 16 * 4,
    "options": {"population_size": 16, "n_subpopulations": 2, "migration_interval": 2},
    "n_samples": 61,
    "checkpoint_every": 1,
}


def main() -> None:
    from baxter_jax.studies.common import evaluator_for
    from baxter_jax.studies.optimization import optimize

    out, k, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    real = uio.write_bytes_atomic
    count = 0
    paths = []

    def faulty(path, data):
        nonlocal count
        count += 1
        paths.append(Path(os.path.relpath(path, out)).as_posix())
        if count == k:
            if mode == "before":
                tmp = Path(path).with_name(Path(path).name + uio.TMP_SUFFIX)
                tmp.write_bytes(data[: len(data) // 2])
                os._exit(137)
            real(path, data)
            os._exit(137)
        return real(path, data)

    uio.write_bytes_atomic = faulty
    base.write_bytes_atomic = faulty
    ev = evaluator_for(backend="rnea", n_samples=RUN["n_samples"])
    best = optimize(
        RUN["method"],
        RUN["preset"],
        RUN["seed"],
        RUN["budget"],
        options=RUN["options"],
        evaluator=ev,
        out_dir=out,
        checkpoint_every=RUN["checkpoint_every"],
        progress=False,
    )
    print(
        json.dumps(
            {
                "writes": count,
                "paths": paths,
                "B": best["B"],
                "best_energy_J": best["best_energy_J"],
            }
        )
    )


if __name__ == "__main__":
    main()
