"""What the first run of each optimize program group costs in a fresh process: tracing, lowering,
persistent-cache reads, small compilations, and the run itself.

    python benchmarks/first_runs.py --cache DIR [--phase fill|warm|profile] [--out FILE.json]

Runs, in one process and one after another, the first seed of every method on ``strict`` and on
``paper`` (which shares its programs with ``paper-t5``), then a second ``strict`` multistart seed
(every program in memory: the run's own cost), with the study's budgets and the persistent
compilation cache in ``--cache``. ``fill`` (an empty cache) compiles; ``warm`` (a new process on
the filled cache) shows what a warm ``reproduce`` pays per group before its runs; ``profile`` is
``warm`` under cProfile and writes each run's top functions next to the record. One JSON record
(rows, device, versions, command).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import tempfile
import time
from pathlib import Path

import jax

UNITS = [(p, m, 0) for p in ("strict", "paper") for m in ("ga", "cmaes", "multistart")] + [
    ("strict", "multistart", 1)
]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", required=True, help="persistent compilation cache folder")
    parser.add_argument("--phase", choices=("fill", "warm", "profile"), default="warm")
    parser.add_argument("--out", help="the JSON record (default: print only)")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as reproduce runs its stages
    jax.config.update("jax_compilation_cache_dir", args.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

    from baxter_jax.pipeline.experiment import load
    from baxter_jax.pipeline.runner import _Run, optimize_run
    from baxter_jax.util.compilation import count_compilations
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import dumps_strict, write_text_atomic

    run = _Run(load("experiments/reproduce.toml"), Path(tempfile.mkdtemp()), {}, False)
    rows = []
    for preset, method, seed in UNITS:
        profile = cProfile.Profile() if args.phase == "profile" else None
        with count_compilations() as counts:
            t0 = time.perf_counter()
            if profile is not None:
                profile.enable()
            optimize_run(run, preset, method, seed, out_dir=run.out / f"{preset}-{method}-{seed}")
            if profile is not None:
                profile.disable()
            wall = time.perf_counter() - t0
        rows.append(
            {"preset": preset, "method": method, "seed": seed, "wall_s": wall, **counts.as_dict()}
        )
        print(f"{preset} {method} seed {seed}: {wall:.2f} s, {counts.summary()}", file=sys.stderr)
        if profile is not None and args.out:
            text = io.StringIO()
            pstats.Stats(profile, stream=text).sort_stats("cumulative").print_stats(60)
            write_text_atomic(
                Path(args.out).with_suffix(f".{preset}-{method}-{seed}.txt"), text.getvalue()
            )
    record = {
        "benchmark": "first-runs",
        "phase": args.phase,
        "cache": args.cache,
        "rows": rows,
        **run_info(),
    }
    text = dumps_strict(record, indent=2)
    print(text)
    if args.out:
        write_text_atomic(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
