"""Variant study of the fused fast path: vectorized over time vs a loop over time blocks.

    python benchmarks/time_loop.py [--batch N] [--chunk N] [--blocks 1,8,64,1201] [--out FILE]
    python benchmarks/time_loop.py --grad [--batch N] [--blocks 64,1201] [--grad-chunks 4096,32768]
                                   [--grad-modes reverse,forward] [--out FILE]

The default `Evaluator.report` evaluates all (candidate, sample) points of a chunk as one
vectorized graph, which XLA splits into several kernels with (chunk x T) intermediates in device
memory. The variant here keeps the time samples in a `lax.fori_loop` over blocks of K samples
(K = T: the default path; K = 1: one sample per iteration), with running trapezoid sums and
peak maxima in the carry, so at most (chunk x K) points are live at a time. Both compute the same
report; the script checks the energies agree (float32, relative) and times each K end to end on a
chunked batch, as `Evaluator.evaluate` does. One JSON row per K.

``--grad`` times `Evaluator.energy_and_grad` (value + exact gradient) instead, for every
(K, grad chunk, grad mode), next to the default energy path in the same process, and checks each
against the first variant's values and gradients. K >= T is the vectorized pass; the looped path's
body is a `jax.checkpoint` (reverse mode keeps only the carry per iteration).
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import Evaluator, params
from baxter_jax.physics import trajectory
from baxter_jax.util.info import run_info


def looped_energy(ev: Evaluator, B, C, block: int):
    """Energy (J) (n,) and peak |tau| (n, 7) with the time samples looped in blocks of `block`."""
    t = ev.task.times()
    n_t = t.size
    n_blocks = -(-n_t // block)
    pad = n_blocks * block - n_t
    w = np.full(n_t, ev.task.t_final_s / (n_t - 1))
    w[0] = w[-1] = 0.5 * w[0]
    t = np.concatenate([t, np.full(pad, t[-1])]).reshape(n_blocks, block)
    w = np.concatenate([w, np.zeros(pad)]).reshape(n_blocks, block)
    t, w = jnp.asarray(t, ev._jdtype), jnp.asarray(w, ev._jdtype)
    B, C = ev._cast(B, C)

    def body(i, carry):
        energy, peak = carry
        q, qd, qdd = trajectory.joint_states(B, C, t[i], ev._start, ev._end)
        tau = ev._torque(q, qd, qdd)
        power = jnp.abs(tau * qd)
        energy = energy + jnp.einsum("k,nkj->n", w[i], power)
        peak = jnp.maximum(peak, jnp.max(jnp.abs(tau), axis=-2))
        return energy, peak

    zeros = jnp.zeros(B.shape[0], ev._jdtype)
    return jax.lax.fori_loop(0, n_blocks, body, (zeros, jnp.zeros(B.shape, ev._jdtype)))


def _timed(fn, repeats: int = 3) -> tuple[float, float, object]:
    """(compile + first call s, best of `repeats` s, last output)."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def grad_study(args, B, C) -> list[dict]:
    """Value + gradient throughput per (time block, grad chunk, grad mode), energy path alongside."""
    ev = Evaluator()
    _, best, _ = _timed(lambda: ev.evaluate(B, C))
    rows = [
        {
            "variant": "energy (Evaluator.evaluate, defaults)",
            "block": ev.time_block,
            "chunk": ev.chunk_size,
            "trajectories_per_s": args.batch / best,
        }
    ]
    print(json.dumps(rows[-1]), flush=True)
    ref = None
    for block in (int(b) for b in args.blocks.split(",")):
        for chunk in (int(c) for c in args.grad_chunks.split(",")):
            for mode in args.grad_modes.split(","):
                ev = Evaluator(time_block=block, grad_chunk_size=chunk, grad_mode=mode)
                try:
                    first, best, out = _timed(lambda ev=ev: ev.energy_and_grad(B, C))
                except jax.errors.JaxRuntimeError as exc:  # out of memory: record it, go on
                    rows.append(
                        {
                            "block": block,
                            "grad_chunk": chunk,
                            "grad_mode": mode,
                            "error": f"{type(exc).__name__}: {str(exc)[:200]}",
                        }
                    )
                    print(json.dumps(rows[-1]), flush=True)
                    continue
                ref = out if ref is None else ref
                diff = [float(np.max(np.abs(a - r)) / np.max(np.abs(r))) for a, r in zip(out, ref)]
                rows.append(
                    {
                        "variant": "value + gradient (Evaluator.energy_and_grad)",
                        "block": ev.time_block,
                        "looped": ev.time_block < ev.task.n_samples,
                        "grad_chunk": chunk,
                        "grad_mode": mode,
                        "trajectories_per_s": args.batch / best,
                        "ratio_to_energy": (args.batch / best) / rows[0]["trajectories_per_s"],
                        "first_call_s": first,
                        "max_rel_diff_vs_first_variant": dict(zip(("E", "dE/dB", "dE/dC"), diff)),
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--grad", action="store_true", help="time value + gradient variants")
    parser.add_argument("--grad-chunks", default="4096,16384,65536")
    parser.add_argument("--grad-modes", default="reverse,forward")
    parser.add_argument("--batch", type=int, default=100_000)
    parser.add_argument("--chunk", type=int, default=8192)
    parser.add_argument("--blocks", default="1,4,16,64,1201")
    parser.add_argument("--out")
    args = parser.parse_args()
    ev = Evaluator(chunk_size=args.chunk)
    b_lo, b_hi, c_lo, c_hi = params.box_bounds("paper")
    rng = np.random.default_rng(0)
    B = rng.uniform(b_lo, b_hi, (args.batch, 7))
    C = rng.uniform(c_lo, c_hi, (args.batch, 7))
    if args.grad:
        record = {
            **run_info(),
            "batch": args.batch,
            "dtype": "float32",
            "backend": ev.backend,
            "rows": grad_study(args, B, C),
        }
        if args.out:
            with open(args.out, "w") as fh:
                json.dump(record, fh, indent=1)
        return
    ref = ev.evaluate(B, C)  # the default (vectorized) path, also warms it up
    t0 = time.perf_counter()
    ref = ev.evaluate(B, C)
    rows = [
        {
            "variant": "vectorized (Evaluator.evaluate)",
            "block": ev.task.n_samples,
            "trajectories_per_s": args.batch / (time.perf_counter() - t0),
        }
    ]
    n_chunks = -(-args.batch // args.chunk)
    Bp = np.concatenate([B, np.repeat(B[-1:], n_chunks * args.chunk - args.batch, 0)])
    Cp = np.concatenate([C, np.repeat(C[-1:], n_chunks * args.chunk - args.batch, 0)])
    with jax.default_matmul_precision("highest"):
        for block in (int(b) for b in args.blocks.split(",")):
            fn = jax.jit(lambda b, c, k=block: looped_energy(ev, b, c, k))
            t0 = time.perf_counter()
            fn(Bp[: args.chunk], Cp[: args.chunk])[0].block_until_ready()
            compile_s = time.perf_counter() - t0
            best = np.inf
            for _ in range(3):
                t0 = time.perf_counter()
                parts = [
                    fn(Bp[i : i + args.chunk], Cp[i : i + args.chunk])
                    for i in range(0, len(Bp), args.chunk)
                ]
                energy = np.concatenate([np.asarray(p[0]) for p in parts])[: args.batch]
                peak = np.concatenate([np.asarray(p[1]) for p in parts])[: args.batch]
                best = min(best, time.perf_counter() - t0)
            err = float(np.max(np.abs(energy - ref.energy_J) / np.abs(ref.energy_J)))
            err_peak = float(
                np.max(np.abs(peak - ref.peak_abs_torque_Nm)) / np.max(ref.peak_abs_torque_Nm)
            )
            rows.append(
                {
                    "variant": "fori_loop over time blocks",
                    "block": block,
                    "trajectories_per_s": args.batch / best,
                    "compile_s": compile_s,
                    "max_rel_energy_diff_vs_vectorized": err,
                    "max_rel_peak_torque_diff": err_peak,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    record = {
        **run_info(),
        "batch": args.batch,
        "chunk": args.chunk,
        "dtype": "float32",
        "backend": ev.backend,
        "rows": rows,
    }
    print(json.dumps(rows[0]))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(record, fh, indent=1)


if __name__ == "__main__":
    main()
