"""Energies and gradients of every backend vs MJX float64 on random box points (docs/cost-and-constraints.md#tolerances errors).

    python benchmarks/compare_backends.py [N] [--out FILE.json]

Needs jax_enable_x64 (set here); float32 rows run with dtype='float32' under x64, so MJX's float32 is
partly float64 (see tests); the rnea path is float32 throughout.
"""

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

from baxter_jax import Evaluator, box_bounds
from baxter_jax.util.info import run_info


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("n", type=int, nargs="?", default=1024)
    parser.add_argument("--out")
    args = parser.parse_args()
    b_lo, b_hi, c_lo, c_hi = box_bounds("paper")
    rng = np.random.default_rng(0)
    B, C = rng.uniform(b_lo, b_hi, (args.n, 7)), rng.uniform(c_lo, c_hi, (args.n, 7))
    ref = Evaluator(backend="mjx", dtype="float64").evaluate(B, C)
    n_grad = min(args.n, 256)
    _, gB_ref, gC_ref = Evaluator(backend="mjx", dtype="float64").energy_and_grad(
        B[:n_grad], C[:n_grad]
    )
    g_ref = np.concatenate([gB_ref, gC_ref], axis=-1)
    rows = []
    for backend, dtype, grad_mode in [
        ("rnea", "float64", "reverse"),
        ("rnea", "float32", "reverse"),
        ("rnea", "float64", "forward"),
        ("rnea", "float32", "forward"),
        ("lagrange", "float64", "reverse"),
    ]:
        ev = Evaluator(backend=backend, dtype=dtype, grad_mode=grad_mode)
        t0 = time.perf_counter()
        r = ev.evaluate(B, C)
        _, gB, gC = ev.energy_and_grad(B[:n_grad], C[:n_grad])
        g = np.concatenate([gB, gC], axis=-1)
        row = {
            "backend": backend,
            "dtype": dtype,
            "grad_mode": grad_mode,
            "n": args.n,
            "max_rel_err_energy": float(np.max(np.abs(r.energy_J - ref.energy_J) / ref.energy_J)),
            "max_rel_err_per_joint_energy": float(
                np.max(
                    np.abs(r.energy_per_joint_J - ref.energy_per_joint_J).max(-1)
                    / np.abs(ref.energy_per_joint_J).max(-1)
                )
            ),
            "max_rel_err_peak_torque": float(
                np.max(
                    np.abs(r.peak_abs_torque_Nm - ref.peak_abs_torque_Nm).max(-1)
                    / ref.peak_abs_torque_Nm.max(-1)
                )
            ),
            "max_rel_err_gradient": float(
                np.max(np.abs(g - g_ref).max(-1) / np.abs(g_ref).max(-1))
            ),
            "wall_s": time.perf_counter() - t0,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({**run_info(), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
