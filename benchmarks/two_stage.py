"""What a two-stage run's block program costs to trace and compile: both stages as one staged
objective, both under ``by_phase``'s cond, and the run without its relaxation stage.

    python benchmarks/two_stage.py [--methods multistart,cmaes] [--out FILE.json]

On ``strict`` a run starts on the problem's relaxation (the energy alone) and then goes on with
the problem itself. The problem's staged functions (``BoxProblem.staged``) give both stages as
one traced function, so the block program holds one copy of the objective for both (and, the
multistart, the strict gradient of the restart); without them ``optim.base.by_phase`` puts each
stage under one ``lax.cond``, a copy of the objective per stage. For each method, one short run
(4 steps, blocks of 2, float32; small populations: the program's size does not depend on them
much) on the strict problem ("two"), the same run with the staged functions removed ("two, by
phase"), and with the relaxation removed ("one"), each in its own fresh programs (no persistent
cache), recording the seconds of tracing, lowering and XLA compilation summed over the run and
those of its largest compilation. The first run also compiles the small op-by-op programs that
the later ones find in memory. One JSON record (rows, device, versions, command).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import time

import jax


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="multistart,cmaes")
    parser.add_argument("--out", help="write the record here (JSON)")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as reproduce runs its stages
    from jax import monitoring

    from baxter_jax.optim import base
    from baxter_jax.problem import Formulation
    from baxter_jax.studies.common import evaluator_for
    from baxter_jax.studies.optimization import METHODS, _problem, optimizer_config
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import write_json_atomic

    events: list[tuple[str, float]] = []
    monitoring.register_event_duration_secs_listener(
        lambda name, seconds, **_: events.append((name.rsplit("/", 1)[-1], seconds))
    )
    small = {
        "multistart": {"n_starts": 8, "n_sobol": 64, "n_uniform": 0, "max_iterations": 4},
        "cmaes": {"population_size": 16},
        "ga": {"population_size": 16, "n_subpopulations": 2},
    }
    strict = _problem(evaluator_for(dtype="float32"), Formulation("strict"))
    rows = []
    for method in args.methods.split(","):
        if method not in small:
            parser.error(f"--methods: expected some of {sorted(small)}, got {method!r}")
        config = dataclasses.replace(optimizer_config(method, None, {}), **small[method])
        for stages, problem in (
            ("two", strict),
            ("two, by phase", dataclasses.replace(strict, staged=None)),
            ("one", dataclasses.replace(strict, relaxation=None, staged=None)),
        ):
            events.clear()
            t0 = time.perf_counter()
            base.run(
                METHODS[method], jax.random.PRNGKey(0), problem, config, max_steps=4, block_steps=2
            )
            wall = time.perf_counter() - t0
            total = collections.Counter()
            for name, seconds in events:
                total[name] += seconds
            compiles = [s for n, s in events if n == "backend_compile_duration"]
            rows.append(
                {
                    "method": method,
                    "stages": stages,
                    "run_s": wall,
                    "trace_s": total["jaxpr_trace_duration"],
                    "lowering_s": total["jaxpr_to_mlir_module_duration"],
                    "compile_s": total["backend_compile_duration"],
                    "compilations": len(compiles),
                    "largest_compile_s": max(compiles, default=0.0),
                }
            )
            r = rows[-1]
            print(
                f"{method}, {stages} stage(s): {r['run_s']:.1f} s; tracing {r['trace_s']:.2f} s, "
                f"compiling {r['compile_s']:.2f} s ({r['compilations']} programs, the largest "
                f"{r['largest_compile_s']:.2f} s)",
                file=sys.stderr,
            )
    record = {"benchmark": "two-stage-block", "rows": rows, **run_info()}
    if args.out:
        write_json_atomic(args.out, record)
        print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
