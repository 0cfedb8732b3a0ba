"""XLA's speed on one model's constants: two equal inertial numbers cost 10x on the CPU.

    python benchmarks/equal_constants.py [--dtype float32] [--batch 2048] [--out FILE.json]

The energy of ``--batch`` trajectories (1201 samples, the ``rnea`` backend, one jitted call, the
best of 3 after compilation) for the study's arm and for the same arm with link 7's centre of
mass moved in x and y, once to two equal coordinates and once to coordinates 1e-7 m apart; each
with the model's numbers as constants XLA folds (``hide_repeated=False``) and as an
``Evaluator`` builds it (constants, or opaque values where two inertial numbers are equal,
``rnea.opaque_inertia``). As constants, equal numbers become one multiplication with several
users, and XLA:CPU's loop for the fused graph runs about 10x slower. Found in the identify
stage, whose fitted centres of mass end on the corners of their boxes (``studies.identify``),
where the box's x and y bounds of link 7 are equal.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def _timed(torque, B, C, repeats: int = 3) -> tuple[float, float, int]:
    import jax

    from baxter_jax import energy_report
    from baxter_jax.energy import default_time_block

    block = default_time_block()  # the Evaluator's default time loop
    block = None if block >= 1201 else block
    fn = jax.jit(lambda b, c: energy_report(b, c, torque=torque, time_block=block).energy_J)
    compiled = fn.lower(B, C).compile()
    energy = compiled(B, C).block_until_ready()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        compiled(B, C).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return best, float(energy[0]), compiled.as_text().count(" multiply(")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--batch", type=int, default=2048)
    parser.add_argument("--out", help="write the record here (JSON)")
    args = parser.parse_args()

    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from baxter_jax import ArmParams, box_bounds
    from baxter_jax.physics.dynamics import rnea_torque_fn
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import dumps_strict, write_text_atomic

    base = ArmParams()
    com = np.asarray(base.com, np.float64)
    moved = {
        "the study's arm": com,
        "link 7's COM at x = y = -0.05 m": np.vstack([com[:6], [-0.05, -0.05, com[6, 2]]]),
        "link 7's COM at x = -0.05, y = -0.0500001 m": np.vstack(
            [com[:6], [-0.05, -0.0500001, com[6, 2]]]
        ),
    }
    rng = np.random.default_rng(0)
    b_lo, b_hi, c_lo, c_hi = box_bounds("paper")
    B = jnp.asarray(rng.uniform(b_lo, b_hi, (args.batch, 7)), args.dtype)
    C = jnp.asarray(rng.uniform(c_lo, c_hi, (args.batch, 7)), args.dtype)
    rows = []
    for label, c in moved.items():
        arm = dataclasses.replace(base, com=tuple(map(tuple, c)))
        for numbers, hide in (("constants", False), ("as built", True)):
            torque = rnea_torque_fn(arm, jnp.dtype(args.dtype), hide_repeated=hide)
            seconds, energy, multiplies = _timed(torque, B, C)
            rows.append(
                {
                    "model": label,
                    "numbers": numbers,
                    "link7_com_m": c[6].tolist(),
                    "wall_s": seconds,
                    "trajectories_per_s": args.batch / seconds,
                    "energy_J_first": energy,
                    "multiplies_in_the_optimized_hlo": multiplies,
                }
            )
            print(
                f"{label:>45}, {numbers:>9}: {seconds:.3f} s ({args.batch / seconds:.3g}/s), "
                f"{multiplies} multiplies"
            )
    record = {
        "benchmark": "equal-constants",
        "dtype": args.dtype,
        "batch": args.batch,
        "n_samples": 1201,
        "rows": rows,
        **run_info(),
    }
    if args.out:
        write_text_atomic(args.out, dumps_strict(record, indent=2) + "\n")
        print(args.out)


if __name__ == "__main__":
    main()
