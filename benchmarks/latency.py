"""Latency of the study: per-stage wall time and XLA compilations, and the GA's dispatch cost.

    python benchmarks/latency.py reproduce [--config FILE.toml] [--quick] [--cache DIR] [--after STAGE:OTHER] [--out FILE.json]
    python benchmarks/latency.py ga [--preset strict] [--block-steps 1,50] [--out FILE.json]

``reproduce`` runs ``baxter-jax reproduce`` in this process (a fresh folder; the persistent
compilation cache in ``--cache``, default a new empty folder, so the first run pays every
compilation; pass the same ``--cache`` again for a warm run) and records per stage its wall time,
XLA compilations and compile time, persistent-cache hits and tracing time
(:mod:`baxter_jax.util.compilation`, as ``results.json`` has them: independent stages run side
by side in processes of their own, ``BAXTER_JAX_WORKERS`` at a time), the run's wall time and
the process's from its start. ``--config FILE.toml`` runs ``baxter-jax run FILE.toml`` instead
(e.g. ``experiments/identify.toml``: one stage's latency, cold and warm, apart from the others).

``ga`` times the GA with the study's settings (population 200, 140 generations, 28 200
evaluations) on one preset: as a process (``baxter-jax optimize``, compilation included) and in
this process after compilation, ``baxter_jax.optim.run`` alone for each ``--block-steps`` K
(steps per dispatch) and the whole ``optimize()`` (its host-side report included).

Each record names the device, versions, command and date (``baxter_jax.util.info.run_info``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

T_PROCESS = time.perf_counter()


def _record(kind: str, data: dict, out: str | None) -> None:
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import dumps_strict, write_text_atomic

    record = {"benchmark": f"latency-{kind}", **data, **run_info()}
    text = dumps_strict(record, indent=2)
    print(text)
    if out:
        write_text_atomic(out, text + "\n")


def reproduce(args: argparse.Namespace) -> None:
    cache = args.cache or tempfile.mkdtemp(prefix="baxter-jax-cache-")
    cache_was_empty = not any(Path(cache).glob("**/*")) if Path(cache).is_dir() else True
    os.environ["BAXTER_JAX_CACHE"] = cache
    import jax

    from baxter_jax.cli import main
    from baxter_jax.pipeline import schedule
    from baxter_jax.util.parallel import default_workers

    for pair in args.after:  # the graph lives in this process, which schedules the stages
        stage, _, other = pair.partition(":")
        if stage not in schedule.DEPENDS or other not in schedule.DEPENDS:
            raise SystemExit(
                f"--after {pair}: expected STAGE:OTHER, two of {list(schedule.DEPENDS)}"
            )
        schedule.DEPENDS[stage] = (*schedule.DEPENDS[stage], other)

    out = Path(tempfile.mkdtemp(prefix="baxter-jax-latency-")) / "run"
    what = ["run", args.config] if args.config else ["reproduce"]
    command = [*what, "--out", str(out), *(["--quick"] if args.quick else [])]
    t0 = time.perf_counter()
    code = main(command)
    wall = time.perf_counter() - t0
    if code != 0:
        raise SystemExit(f"reproduce exited {code}")
    results = json.loads((out / "results.json").read_text())
    # each stage's wall time and compilations, counted where it ran (its own process when the
    # stages run side by side), as results.json records them
    keys = ("wall_s", "compilations", "compile_s", "cache_hits", "cache_hit_s", "trace_s")
    stages = {name: {k: st[k] for k in keys} for name, st in results["stages"].items()}
    total = {k: sum(st[k] for st in stages.values()) for k in keys[1:]}
    for stage, s in stages.items():
        print(
            f"{stage:>12}: {s['wall_s']:7.1f} s  {s['compilations']:4d} compilations "
            f"({s['compile_s']:.1f} s), {s['cache_hits']} cache hits, trace {s['trace_s']:.1f} s",
            file=sys.stderr,
        )
    _record(
        "reproduce",
        {
            "reproduce_command": ["baxter-jax", *command],
            "quick": bool(args.quick),
            "cache": cache,
            "cache_was_empty": cache_was_empty,
            "backend": jax.default_backend(),
            "stages": stages,
            "stage_workers": default_workers(),
            "stage_graph": schedule.DEPENDS,
            "run_wall_s": round(wall, 3),
            "process_wall_s": round(time.perf_counter() - T_PROCESS, 3),
            "total": {k: round(v, 4) for k, v in total.items()},
            "energies_J": {
                k: v["energy_J"] for k, v in sorted(results.get("optimize_runs", {}).items())
            },
            # inside the stages: the optimize runs' own wall times (summed), the step-size
            # settings' timed runs per preset, the experiment's closed loops, fit and figures
            "optimize_runs_wall_s": round(
                sum(v["wall_s"] for v in results.get("optimize_runs", {}).values()), 3
            ),
            "stepsize_rows_wall_s": {
                p: round(sum(r["wall_s"] for r in v.get("rows", [])), 3)
                for p, v in results.get("stepsize", {}).items()
                if isinstance(v, dict)
            },
            "experiment_parts_wall_s": results.get("experiment", {}).get("wall_s"),
        },
        args.out,
    )


def ga(args: argparse.Namespace) -> None:
    command = [
        sys.executable, "-m", "baxter_jax.cli", "optimize", "--method", "ga",
        "--preset", args.preset, "--no-progress", "--json",
    ]  # fmt: skip
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    process_s = time.perf_counter() - t0
    process_energy = json.loads(done.stdout)["best_energy_J"]

    import jax

    from baxter_jax.optim import base
    from baxter_jax.optim import ga as ga_module
    from baxter_jax.problem import make_problem
    from baxter_jax.studies.common import evaluator_for
    from baxter_jax.studies.optimization import optimize, optimizer_config
    from baxter_jax.util.compilation import count_compilations

    evaluator = evaluator_for()
    problem = make_problem(args.preset, evaluator)
    config = optimizer_config("ga", None, {})
    key = jax.random.PRNGKey(0)
    rows = {}
    for k in (int(v) for v in args.block_steps.split(",")):
        with count_compilations() as first:
            t0 = time.perf_counter()
            out = base.run(ga_module, key, problem, config, max_steps=140, block_steps=k)
            first_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            again = base.run(ga_module, key, problem, config, max_steps=140, block_steps=k)
            jax.block_until_ready(again.state)
            times.append(time.perf_counter() - t0)
        assert again.result.fun == out.result.fun
        rows[str(k)] = {
            "first_s": round(first_s, 4),
            "first_compilations": first.as_dict(),
            "after_compilation_s": [round(t, 4) for t in times],
            "best_after_compilation_s": round(min(times), 4),
            "best_f": float(out.result.fun),
            "evaluations": int(out.result.n_fev),
        }
        print(f"block_steps {k}: first {first_s:.2f} s, then {min(times):.3f} s", file=sys.stderr)
    optimize("ga", args.preset, 0, progress=False, evaluator=evaluator)  # compiles the report
    t0 = time.perf_counter()
    record = optimize("ga", args.preset, 0, progress=False, evaluator=evaluator)
    optimize_s = time.perf_counter() - t0
    _record(
        "ga",
        {
            "preset": args.preset,
            "settings": "population 200, 140 generations (study), seed 0",
            "process": {"command": command[1:], "wall_s": round(process_s, 3)},
            "process_energy_J": process_energy,
            "run_by_block_steps": rows,
            "optimize_after_compilation_s": round(optimize_s, 4),
            "optimize_energy_J": record["best_energy_J"],
            "backend": jax.default_backend(),
        },
        args.out,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    rep = sub.add_parser("reproduce")
    rep.add_argument(
        "--config", metavar="FILE.toml", help="an experiment config (default: reproduce)"
    )
    rep.add_argument("--quick", action="store_true")
    rep.add_argument("--cache", help="persistent compilation cache (default: a new empty one)")
    rep.add_argument("--out")
    rep.add_argument(
        "--after",
        action="append",
        default=[],
        metavar="STAGE:OTHER",
        help="start STAGE only after OTHER (a variant of the stage graph; repeatable)",
    )
    g = sub.add_parser("ga")
    g.add_argument("--preset", default="strict")
    g.add_argument("--block-steps", default="1,50")
    g.add_argument("--repeat", type=int, default=3)
    g.add_argument("--out")
    args = parser.parse_args()
    (reproduce if args.what == "reproduce" else ga)(args)


if __name__ == "__main__":
    main()
