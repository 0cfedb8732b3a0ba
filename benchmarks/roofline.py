"""Device-only time, XLA's operation and byte counts, and kernel count of one compiled energy chunk.

    python benchmarks/roofline.py [--backend rnea] [--chunk 8192] [--time-block K]
                                  [--peak-flops F] [--peak-bandwidth B]

Times the jitted chunk function alone (inputs already on the device, `block_until_ready`), reads
`cost_analysis()` of the compiled executable (flops, transcendentals, bytes accessed) and counts the
fusions/kernels in its optimized HLO, then reports the fraction of the given peak compute rate and
memory bandwidth that the measured time reaches. Peaks default to an H100 SXM's datasheet values
(67 TFLOP/s FP32 without tensor cores, 3.35 TB/s HBM3); pass your device's.

``--time-block K`` (K < 1201) times the looped path (:mod:`baxter_jax.physics.timeloop`). XLA's cost
analysis counts a loop body once, not once per iteration, so the row also gives the counts of the
vectorized pass of the same chunk (the same arithmetic) and takes its operations per point for the
fraction of peak; the looped path's device-memory traffic is reported as XLA counts it, times the
number of blocks (an upper bound: the carry and the inputs it names are small).
"""

import argparse
import json
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import Evaluator, box_bounds, cpu_compiler_options
from baxter_jax.util.info import run_info


def _compiled(ev: Evaluator, B, C):
    """The compiled `report` of one chunk and its XLA cost analysis."""
    fn = jax.jit(lambda b, c: ev.report(b, c), compiler_options=cpu_compiler_options(ev.backend))
    with jax.default_matmul_precision(ev.precision):
        compiled = fn.lower(B, C).compile()
    cost = compiled.cost_analysis()
    return compiled, cost[0] if isinstance(cost, list) else cost


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--backend", default="rnea")
    parser.add_argument("--chunk", type=int, default=8192)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--time-block", type=int, help="samples per loop iteration (default: all)")
    parser.add_argument("--peak-flops", type=float, default=67e12)
    parser.add_argument("--peak-bandwidth", type=float, default=3.35e12)
    parser.add_argument("--out")
    args = parser.parse_args()
    ev = Evaluator(backend=args.backend, time_block=args.time_block or 10**9)
    b_lo, b_hi, c_lo, c_hi = box_bounds("paper")
    rng = np.random.default_rng(0)
    B = jnp.asarray(rng.uniform(b_lo, b_hi, (args.chunk, 7)), jnp.float32)
    C = jnp.asarray(rng.uniform(c_lo, c_hi, (args.chunk, 7)), jnp.float32)
    compiled, cost = _compiled(ev, B, C)
    n_blocks = 1
    if ev.time_block < ev.task.n_samples:
        vectorized = Evaluator(backend=args.backend, time_block=10**9)
        n_blocks = -(-ev.task.n_samples // ev.time_block)
        loop_cost, cost = cost, _compiled(vectorized, B, C)[1]
    hlo = compiled.as_text()
    kernels = len(re.findall(r"^\s*(?:ROOT\s+)?\S+ = \S+ fusion\(", hlo, flags=re.MULTILINE))
    jax.block_until_ready(compiled(B, C))
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(B, C))
        times.append(time.perf_counter() - t0)
    best = min(times)
    points = args.chunk * ev.task.n_samples
    flops = float(cost.get("flops", float("nan")))
    nbytes = float(cost.get("bytes accessed", float("nan")))
    row = {
        "backend": args.backend,
        "chunk": args.chunk,
        "time_block": min(ev.time_block, ev.task.n_samples),
        "device_s": best,
        "trajectories_per_s": args.chunk / best,
        "points_per_s": points / best,
        "flops_per_point": flops / points,
        "transcendentals_per_point": float(cost.get("transcendentals", float("nan"))) / points,
        "bytes_per_point": nbytes / points,
        "fusion_kernels": kernels,
        "fraction_of_peak_flops": flops / best / args.peak_flops,
        "fraction_of_peak_bandwidth": nbytes / best / args.peak_bandwidth,
    }
    if n_blocks > 1:  # bytes: the loop's own count; flops: the vectorized pass's
        loop_bytes = float(loop_cost.get("bytes accessed", float("nan"))) * n_blocks
        row["counts_from"] = "flops: vectorized pass of the same chunk; bytes: loop body x blocks"
        row["bytes_per_point"] = loop_bytes / points
        row["fraction_of_peak_bandwidth"] = loop_bytes / best / args.peak_bandwidth
    print(json.dumps(row))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({**run_info(), "peaks": vars(args), "rows": [row]}, f, indent=1)


if __name__ == "__main__":
    main()
