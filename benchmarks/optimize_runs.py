"""What the optimize stage's runs cost once their programs are compiled: per-run wall times.

    python benchmarks/optimize_runs.py [--config experiments/reproduce.toml] [--passes 2]
                                       [--units N] [--out DIR]

The stage's runs (every preset x method x seed of the config, its budgets and options) one after
another in one process, as `reproduce` with BAXTER_JAX_WORKERS=1 runs them, each followed by the
float64 record of its optimum that the stage saves. The first pass compiles (every program of a
method's first run; runs that share programs find them compiled); a second pass has every
program in memory, so its times are the runs' own: device work and the host loop around it,
without tracing, compiling or reading the persistent cache. Per run: the wall time of
`optimize`, of the record, and the compilations during both. `--units N`: only the first N runs
(a smoke test). One JSON record (rows, device, versions, command) goes to `--out`.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import jax


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="experiments/reproduce.toml")
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument("--units", type=int, help="only the first N runs")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    if args.passes < 1:
        parser.error(f"--passes must be >= 1, got {args.passes}")
    jax.config.update("jax_enable_x64", True)  # the float64 records, as reproduce enables it

    from baxter_jax.pipeline.experiment import load
    from baxter_jax.pipeline.runner import _Run, optimize_run
    from baxter_jax.util.compilation import count_compilations
    from baxter_jax.util.info import record_name, run_info
    from baxter_jax.util.io import write_json_atomic

    experiment = load(args.config)
    cfg = experiment.optimize
    scratch = Path(tempfile.mkdtemp(prefix="baxter-jax-optimize-runs-"))
    run = _Run(experiment, scratch, {}, False)
    units = [(p, m, s) for p in cfg.presets for m in cfg.methods for s in cfg.seeds]
    units = units[: args.units] if args.units else units
    rows, passes = [], []
    for rep in range(args.passes):
        pass_start = time.perf_counter()
        for preset, method, seed in units:
            with count_compilations() as counts:
                t0 = time.perf_counter()
                folder = scratch / f"pass{rep}" / preset / method / f"seed{seed}"
                best = optimize_run(run, preset, method, seed, out_dir=folder)
                t1 = time.perf_counter()
                record = run.record(best["B"], best["C"], f"{preset}/{method}/seed{seed}")
                t2 = time.perf_counter()
            rows.append(
                {
                    "pass": rep,
                    "preset": preset,
                    "method": method,
                    "seed": seed,
                    "optimize_s": t1 - t0,
                    "record_s": t2 - t1,
                    "evaluations": best["evaluations"],
                    "energy_J": record["energy_J"],
                    **counts.as_dict(),
                }
            )
            print(
                f"pass {rep} {preset:9s} {method:10s} seed {seed}: optimize {t1 - t0:6.2f} s, "
                f"record {t2 - t1:5.2f} s, {counts.summary()}",
                file=sys.stderr,
                flush=True,
            )
        passes.append(time.perf_counter() - pass_start)
        print(f"pass {rep}: {passes[-1]:.1f} s", file=sys.stderr, flush=True)
    info = run_info()
    path = Path(args.out) / record_name("optimize-runs", info)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        path,
        {
            "benchmark": "optimize-runs",
            "config": args.config,
            "pass_wall_s": passes,
            "rows": rows,
            **info,
        },
    )
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
