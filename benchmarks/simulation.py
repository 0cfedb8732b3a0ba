"""Closed-loop throughput: the batched MJX rollout (float32) vs a C MuJoCo mj_step loop, same run.

    python benchmarks/simulation.py --batches 1024,8192 --out benchmarks/results      # a GPU
    python benchmarks/simulation.py --batches 8,32 --t-final 1 --out benchmarks/results  # CPU, quick

Rows: for each batch size, rollouts/s and physics steps/s of `simulation.mjx_rollout` (pd-gravity,
1 ms steps, the contact-free scene, candidates drawn uniformly in the study's box), timed on a second
call after a compiling first call (compile time reported apart), with the float32 energies of the
first 4 candidates checked against the float64 C loop. Baselines in the same process: the
C MuJoCo closed loop of `control.rollout_c` (the same controller, one candidate at a time, Python
loop, timed after a warm-up run) and a bare `mj_step` loop with constant controls (the physics alone). Writes one JSON record
(device, versions, command, rows) under --out.
"""

import argparse
import json
import os
import time

import jax.numpy as jnp
import mujoco
import numpy as np

from baxter_jax import box_bounds
from baxter_jax.physics import closed_loop, control, scene
from baxter_jax.studies import simulation
from baxter_jax.util.info import record_name, run_info


def _counts(text: str) -> list[int]:
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or min(values) < 1:
        raise SystemExit(f"--batches needs positive integers, got {text!r}")
    return values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="8,32", help="comma-separated candidate counts")
    parser.add_argument("--t-final", type=float, default=12.0, help="duration of each run (s)")
    parser.add_argument("--dt", type=float, default=1e-3, help="physics step (s)")
    parser.add_argument("--chunk-size", type=int, default=8192, help="candidates per MJX chunk")
    parser.add_argument("--controller", choices=control.CONTROLLERS, default="pd-gravity")
    parser.add_argument("--baseline-runs", type=int, default=3, help="C closed-loop runs timed")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    batches = _counts(args.batches)
    rng = np.random.default_rng(0)
    b_lo, b_hi, c_lo, c_hi = box_bounds("paper")
    n_steps = control.n_steps(args.t_final, args.dt)

    mj = scene.scene_model(with_object=False)
    mj.opt.timestep = args.dt
    B = rng.uniform(b_lo, b_hi, (args.baseline_runs, 7))
    C = rng.uniform(c_lo, c_hi, (args.baseline_runs, 7))
    control.rollout_c(mj, B[0], C[0], controller=args.controller, t_final_s=args.t_final)  # warm-up
    t0 = time.perf_counter()
    for b, c in zip(B, C):
        control.rollout_c(mj, b, c, controller=args.controller, t_final_s=args.t_final)
    c_loop_s = (time.perf_counter() - t0) / args.baseline_runs
    d = mujoco.MjData(mj)
    d.ctrl[:] = 1.0
    t0 = time.perf_counter()
    for _ in range(n_steps):
        mujoco.mj_step(mj, d)
    bare_s = time.perf_counter() - t0
    baselines = {
        "c_closed_loop": {
            "rollouts_per_s": 1.0 / c_loop_s,
            "steps_per_s": n_steps / c_loop_s,
            "runs": args.baseline_runs,
        },
        "c_mj_step_bare": {"steps_per_s": n_steps / bare_s, "steps": n_steps},
    }
    print(
        f"C closed loop: {n_steps / c_loop_s:.3g} steps/s; bare mj_step: {n_steps / bare_s:.3g} steps/s"
    )

    rows = []
    for n in batches:
        roll = simulation.mjx_rollout(
            jnp.float32,
            controller=args.controller,
            t_final_s=args.t_final,
            dt=args.dt,
            chunk_size=min(n, args.chunk_size),
        )
        Bn, Cn = rng.uniform(b_lo, b_hi, (n, 7)), rng.uniform(c_lo, c_hi, (n, 7))
        t0 = time.perf_counter()
        roll(Bn, Cn)
        first_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = roll(Bn, Cn)
        wall_s = time.perf_counter() - t0
        # float32 MJX against the float64 C loop on the first candidates: is the fast path right?
        n_check = min(n, 4)
        c_energy = np.array(
            [
                closed_loop.measurements(
                    control.rollout_c(mj, b, c, controller=args.controller, t_final_s=args.t_final)
                )["measured_energy_J"]
                for b, c in zip(Bn[:n_check], Cn[:n_check])
            ]
        )
        row = {
            "batch": n,
            "chunk_size": min(n, args.chunk_size),
            "first_call_s": first_s,
            "wall_s": wall_s,
            "rollouts_per_s": n / wall_s,
            "steps_per_s": n * n_steps / wall_s,
            "finite": bool(np.all(np.isfinite(out["measured_energy_J"]))),
            "max_rel_err_energy_vs_c_float64": float(
                np.max(np.abs(out["measured_energy_J"][:n_check] / c_energy - 1.0))
            ),
        }
        rows.append(row)
        print(
            f"MJX batch {n}: {row['rollouts_per_s']:.3g} rollouts/s, {row['steps_per_s']:.3g} "
            f"steps/s (first call {first_s:.1f} s)"
        )

    info = run_info()
    record = {
        "benchmark": "simulation",
        "dtype": "float32",
        "controller": args.controller,
        "t_final_s": args.t_final,
        "dt_s": args.dt,
        "n_steps": n_steps,
        "baselines": baselines,
        "rows": rows,
        **info,
    }
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, record_name("simulation", info))
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(record, fh, indent=1, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)
    print(path)


if __name__ == "__main__":
    main()
