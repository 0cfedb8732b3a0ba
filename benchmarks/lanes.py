"""Seeds as lanes of one program against one run after another: wall time with every program
compiled, and the energies of both.

    python benchmarks/lanes.py [--presets strict,paper] [--methods ga,cmaes,multistart]
                               [--seeds 0,1,2] [--passes 2] [--out DIR]

For each preset and method, the seeds with the study's default budgets and the reproduction's
options (float32, 50 steps per dispatch) run first one after another (`optim.run`, as the optimize
stage runs them) and then as lanes of one program (`optim.run_lanes`); each pass repeats both, so
the last pass has every program in memory and times the runs themselves (device work and the
host loop around it). One JSON record (rows, device, versions, command) goes to ``--out``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="strict,paper")
    parser.add_argument("--methods", default="ga,cmaes,multistart")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as reproduce runs its stages

    from baxter_jax.optim import base
    from baxter_jax.problem import Formulation
    from baxter_jax.studies.common import evaluator_for
    from baxter_jax.studies.optimization import (
        DEFAULT_BLOCK_STEPS,
        METHODS,
        _problem,
        _total_steps,
        optimizer_config,
    )
    from baxter_jax.util.compilation import count_compilations
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import dumps_strict, write_text_atomic

    evaluator = evaluator_for(dtype="float32")
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    for preset in args.presets.split(","):
        problem = _problem(evaluator, Formulation(preset))
        for method in args.methods.split(","):
            config = optimizer_config(method, None, {})
            steps = _total_steps(method, config)
            keys = [jax.random.PRNGKey(s) for s in seeds]
            for p in range(args.passes):
                for mode in ("one at a time", "lanes"):
                    with count_compilations() as counts:
                        t0 = time.perf_counter()
                        if mode == "lanes":
                            outs = base.run_lanes(
                                METHODS[method], keys, problem, config, max_steps=steps,
                                block_steps=DEFAULT_BLOCK_STEPS,
                            )  # fmt: skip
                        else:
                            outs = []
                            for key in keys:
                                outs.append(
                                    base.run(
                                        METHODS[method],
                                        key,
                                        problem,
                                        config,
                                        max_steps=steps,
                                        block_steps=DEFAULT_BLOCK_STEPS,
                                    )
                                )
                        wall = time.perf_counter() - t0
                    row = {
                        "preset": preset,
                        "method": method,
                        "mode": mode,
                        "pass": p,
                        "seeds": seeds,
                        "wall_s": wall,
                        "objective_J": [float(o.result.fun) for o in outs],
                        "evaluations": [int(o.result.n_fev) for o in outs],
                        "gradient_evaluations": [int(o.result.n_gev) for o in outs],
                        "steps": [len(o.history["step"]) for o in outs],
                        **counts.as_dict(),
                    }
                    rows.append(row)
                    print(
                        f"{preset} {method} {mode} pass {p}: {wall:.2f} s, {counts.summary()}, "
                        f"objective {row['objective_J']}",
                        file=sys.stderr,
                        flush=True,
                    )
    record = {"benchmark": "lanes", "rows": rows, **run_info()}
    text = dumps_strict(record, indent=2)
    out = Path(args.out)
    device = record["device"]["device_kind"].lower().replace(" ", "-")
    path = out / f"lanes-{device}-{time.strftime('%Y%m%dT%H%M%S')}.json"
    write_text_atomic(path, text)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
