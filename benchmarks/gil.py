"""Does JAX hold Python's GIL while it traces, compiles or reads a program from the persistent
cache? A spinner thread counts its loop iterations while the main thread runs one optimization.

    python benchmarks/gil.py --cache DIR [--method cmaes] [--phase fill|warm] [--out FILE.json]

``fill`` (an empty cache) compiles the run's programs; ``warm`` (a new process on the filled
cache) reads them. For every tracing, lowering, compilation and cache read of 50 ms or more, the
record gives the spinner's rate during it relative to its rate before the run: about 0 where the
main thread holds the GIL in C++ code, about 0.5 where it runs Python (the two threads take
turns), about 1 where it waits without the GIL (on a host with a core to spare). One JSON record
(windows, device, versions, command).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import jax
import numpy as np


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", required=True, help="persistent compilation cache folder")
    parser.add_argument("--method", choices=("ga", "cmaes", "multistart"), default="cmaes")
    parser.add_argument("--phase", choices=("fill", "warm"), default="warm")
    parser.add_argument("--out", help="the JSON record (default: print only)")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as reproduce runs its stages
    jax.config.update("jax_compilation_cache_dir", args.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

    from jax import monitoring

    from baxter_jax.optim import base
    from baxter_jax.problem import Formulation
    from baxter_jax.studies.common import evaluator_for
    from baxter_jax.studies.optimization import METHODS, _problem, _total_steps, optimizer_config
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import dumps_strict, write_text_atomic

    events: list[tuple[str, float, float]] = []

    def listener(name: str, seconds: float, **_: object) -> None:
        now = time.perf_counter()
        events.append((name, now - seconds, now))

    monitoring.register_event_duration_secs_listener(listener)
    problem = _problem(evaluator_for(dtype="float32"), Formulation("strict"))
    config = optimizer_config(args.method, None, {})
    ticks: list[float] = []
    stop = threading.Event()
    per_tick = 2000

    def spin() -> None:
        n = 0
        while not stop.is_set():
            n += 1
            if n % per_tick == 0:
                ticks.append(time.perf_counter())

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    time.sleep(1.0)  # the spinner's rate alone
    t0 = time.perf_counter()
    base.run(
        METHODS[args.method],
        jax.random.PRNGKey(0),
        problem,
        config,
        max_steps=_total_steps(args.method, config),
        block_steps=50,
    )
    t1 = time.perf_counter()
    stop.set()
    spinner.join()
    at = np.asarray(ticks)

    def rate(a: float, b: float) -> float:
        return per_tick * int(((at >= a) & (at < b)).sum()) / max(b - a, 1e-9)

    alone = rate(at[0], t0)
    kinds = ("trace", "mlir", "backend_compile", "cache_retrieval")
    windows = [
        {"event": name, "s": b - a, "spinner_rate_vs_alone": rate(a, b) / alone}
        for name, a, b in events
        if b - a >= 0.05 and any(k in name for k in kinds)
    ]
    record = {
        "benchmark": "gil",
        "phase": args.phase,
        "method": args.method,
        "run_s": t1 - t0,
        "spinner_iterations_per_s_alone": alone,
        "windows": windows,
        **run_info(),
    }
    text = dumps_strict(record, indent=1)
    print(text)
    if args.out:
        write_text_atomic(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
