"""The fused Pallas kernel (backend 'rnea-pallas'): accuracy against float64 MJX, tuning, throughput.

    python benchmarks/kernel.py reference --out FILE      # float64 MJX on the CPU (x64), once
    python benchmarks/kernel.py gpu --reference FILE --out DIR [--quick]
    python benchmarks/kernel.py accuracy --reference FILE --out FILE.json [--backends rnea-pallas,rnea]

``reference`` evaluates random candidates of the study's box and corners of it with MJX in
float64 (energies, peaks, arrival errors, and the gradients of the energy and of the strict
objective), the independent reference the float32 kernel is held to (1e-5 relative on energies,
1e-3 on gradients, docs/numerics.md). ``gpu`` runs, in one process on one GPU:

1. the float32 checks of ``rnea-pallas`` (and of ``rnea`` in the same run) against that reference;
2. a sweep of the kernel's block and warp settings (forward at 1e6, adjoint at 2.6e5 candidates,
   device arrays in and out: the kernel alone);
3. the throughput of every backend end to end through ``Evaluator`` (as ``baxter-jax bench``
   measures: host input, checks, chunks, copies back) at batches 1e3-1e7, energy and value+grad,
   and the C MuJoCo ``mj_inverse`` loop;

and writes one JSON record (device, versions, command, every row) into DIR. The profiler's
register and spill counts come from ``ncu`` on ``python benchmarks/kernel.py profile``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax import Evaluator, params
from baxter_jax.physics import pallas_kernel, rnea
from baxter_jax.physics.model import mj_model
from baxter_jax.problem import make_problem
from baxter_jax.studies.bench import _timed, c_mujoco_baseline
from baxter_jax.util.info import run_info
from baxter_jax.util.io import write_json_atomic


def _candidates(n_random: int, n_corners: int, seed: int = 17) -> tuple[np.ndarray, np.ndarray]:
    """Random points of the study's box, then corners (all-low, all-high, then random ones)."""
    b_lo, b_hi, c_lo, c_hi = (np.asarray(v) for v in params.box_bounds("paper"))
    lo, hi = np.concatenate([b_lo, c_lo]), np.concatenate([b_hi, c_hi])
    rng = np.random.default_rng(seed)
    x = rng.uniform(lo, hi, (n_random, 14))
    bits = rng.integers(0, 2, (n_corners, 14))
    bits[:2] = [[0] * 14, [1] * 14]
    corners = np.where(bits == 1, hi, lo)
    x = np.concatenate([x, corners[:n_corners]])
    return x[:, :7], x[:, 7:]


def reference(args) -> None:
    jax.config.update("jax_enable_x64", True)
    ev = Evaluator(backend="mjx", dtype="float64")
    B, C = _candidates(args.n_random, args.n_corners)
    t0 = time.perf_counter()
    rep = ev.evaluate(B, C)
    gsel = np.r_[np.arange(args.n_grad // 2), args.n_random + np.arange(args.n_grad // 2)]
    g = ev.energy_and_grad(B[gsel], C[gsel])
    strict = make_problem("strict", ev)
    x = np.concatenate([B[gsel], C[gsel]], axis=-1)
    value, grad = jax.jit(strict.value_and_grad, compiler_options=strict.compiler_options)(x)
    record = {
        **run_info(),
        "what": "float64 MJX reference for benchmarks/kernel.py gpu",
        "seconds": time.perf_counter() - t0,
        "n_random": args.n_random,
        "B": B.tolist(),
        "C": C.tolist(),
        "energy_per_joint_J": np.asarray(rep.energy_per_joint_J).tolist(),
        "peak_abs_torque_Nm": np.asarray(rep.peak_abs_torque_Nm).tolist(),
        "peak_abs_velocity_rad_s": np.asarray(rep.peak_abs_velocity_rad_s).tolist(),
        "arrival_error_deg": np.asarray(rep.arrival_error_deg).tolist(),
        "energy_grad_rows": gsel.tolist(),
        "dE_dB": np.asarray(g[1]).tolist(),
        "dE_dC": np.asarray(g[2]).tolist(),
        "strict_rows": gsel.tolist(),
        "strict_value_J": np.asarray(value).tolist(),
        "strict_grad": np.asarray(grad).tolist(),
    }
    write_json_atomic(args.out, record)
    print(f"wrote {args.out} ({record['seconds']:.0f} s)")


def _rel(x, ref) -> float:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    if not np.all(np.isfinite(x)):
        return float("inf")
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


def _rel_rows(x, ref) -> float:
    """Worst row's ||x - ref||_inf / ||ref||_inf (each candidate judged on its own scale)."""
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    if not np.all(np.isfinite(x)):
        return float("inf")
    return float(np.max(np.max(np.abs(x - ref), axis=-1) / np.max(np.abs(ref), axis=-1)))


def accuracy(ref: dict, backends) -> list[dict]:
    """Float32 reports and gradients of each backend vs the float64 MJX reference."""
    B, C = np.asarray(ref["B"]), np.asarray(ref["C"])
    rows = []
    for backend in backends:
        ev = Evaluator(backend=backend)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rep = ev.evaluate(B, C)
            rows_g = ref["energy_grad_rows"]
            _, dB, dC = ev.energy_and_grad(B[rows_g], C[rows_g])
        sel = ref["strict_rows"]
        strict = make_problem("strict", ev)
        value, grad = jax.jit(strict.value_and_grad)(np.concatenate([B[sel], C[sel]], axis=-1))
        e_ref = np.asarray(ref["energy_per_joint_J"])
        row = {
            "backend": backend,
            "dtype": "float32",
            "candidates": len(B),
            "box_corners": len(B) - ref["n_random"],
            "energy_rel": _rel(np.asarray(rep.energy_J), e_ref.sum(-1)),
            "energy_rel_worst_candidate": _rel_rows(
                np.asarray(rep.energy_J)[:, None], e_ref.sum(-1)[:, None]
            ),
            "energy_per_joint_rel": _rel(rep.energy_per_joint_J, e_ref),
            "peak_torque_rel": _rel(rep.peak_abs_torque_Nm, ref["peak_abs_torque_Nm"]),
            "peak_velocity_rel": _rel(rep.peak_abs_velocity_rad_s, ref["peak_abs_velocity_rad_s"]),
            "arrival_rel": _rel(rep.arrival_error_deg, ref["arrival_error_deg"]),
            "energy_grad_rel": _rel(
                np.concatenate([dB, dC], -1), np.concatenate([ref["dE_dB"], ref["dE_dC"]], -1)
            ),
            "energy_grad_rel_worst_candidate": _rel_rows(
                np.concatenate([dB, dC], -1), np.concatenate([ref["dE_dB"], ref["dE_dC"]], -1)
            ),
            "strict_value_rel": _rel(value, ref["strict_value_J"]),
            "strict_grad_rel": _rel(grad, ref["strict_grad"]),
            "strict_grad_rel_worst_candidate": _rel_rows(grad, ref["strict_grad"]),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def _random_batch(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    b_lo, b_hi, c_lo, c_hi = params.box_bounds("paper")
    rng = np.random.default_rng(seed)
    return rng.uniform(b_lo, b_hi, (n, 7)), rng.uniform(c_lo, c_hi, (n, 7))


def _best(fn, *args, repeats: int = 3) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best


def sweep(configs, n_fwd: int, n_bwd: int) -> list[dict]:
    """The kernel alone (device arrays in and out) per (block, num_warps): forward and adjoint."""
    chain = rnea.chain_from_model(mj_model())
    move = Evaluator().move()
    rows = []
    for block, warps, grad in configs:
        cfg = pallas_kernel.KernelConfig(
            chain,
            params.N_SAMPLES,
            block=block,
            num_warps=warps,
            grad_block=block,
            grad_num_warps=warps,
        )
        n = n_bwd if grad else n_fwd
        B, C = (jnp.asarray(a, jnp.float32) for a in _random_batch(n, seed=3))

        def integrals(b, c, cfg=cfg):
            return pallas_kernel.time_integrals(
                cfg, b, c, move.start_deg, move.end_deg, move.t_final_s
            )

        if grad:
            fn = jax.jit(jax.grad(lambda b, c: integrals(b, c)[0].sum(), argnums=(0, 1)))
        else:
            fn = jax.jit(integrals)
        try:
            first, best = _best(fn, B, C)
        except (
            jax.errors.JaxRuntimeError,
            ValueError,
            NotImplementedError,
        ) as err:  # a config Triton cannot compile is a result, not a crash
            rows.append(
                {"block": block, "num_warps": warps, "grad": grad, "error": repr(err)[:500]}
            )
            print(rows[-1], flush=True)
            continue
        row = {
            "block": block,
            "num_warps": warps,
            "grad": grad,
            "batch": n,
            "first_call_s": first,
            "kernel_s": best,
            "trajectories_per_s": n / best,
            "points_per_s": n * params.N_SAMPLES / best,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def throughput(plan, save=None) -> list[dict]:
    """End to end through Evaluator (as `baxter-jax bench` times it), per backend and batch."""
    rows: list[dict] = []
    for backend, kind, sizes in plan:
        ev = Evaluator(backend=backend)
        fn = ev.evaluate if kind == "energy" else ev.energy_and_grad
        for n in sizes:
            B, C = _random_batch(n)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                first, best = _timed(fn, B, C, min_seconds=0.5, max_repeats=3)
            row = {
                "backend": backend,
                "kind": kind,
                "dtype": "float32",
                "batch": n,
                "chunk_size": ev.chunk_size if kind == "energy" else ev.grad_chunk_size,
                "first_call_s": first,
                "wall_s": best,
                "trajectories_per_s": n / best,
                "points_per_s": n * params.N_SAMPLES / best,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
            if save is not None:
                save(rows)
    return rows


def profile(args) -> None:
    """One forward and one adjoint launch at the Evaluator's defaults, for ncu."""
    ev = Evaluator(backend="rnea-pallas")
    B, C = (jnp.asarray(a, jnp.float32) for a in _random_batch(args.batch, seed=5))
    jax.block_until_ready(jax.jit(ev.energy)(B, C))
    g = jax.jit(jax.grad(lambda b, c: ev.objective(b, c, gradient=True).sum(), argnums=(0, 1)))
    jax.block_until_ready(g(B, C))


def gpu(args) -> None:
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    info = run_info()
    path = out / f"kernel-{info['device']['device_kind'].replace(' ', '-').lower()}.json"
    record = {**info, "n_samples": params.N_SAMPLES, "t_final_s": params.T_FINAL_S}

    def save():
        write_json_atomic(path, record)

    ref = json.loads(pathlib.Path(args.reference).read_text())
    record["reference"] = {k: ref[k] for k in ("date_utc", "command", "versions", "device")}
    if args.lean:  # the targets' rows first, then accuracy and the same run's XLA baseline
        record["throughput"] = throughput(
            [("rnea-pallas", "energy", [10**6]), ("rnea-pallas", "value_and_grad", [10**6])],
            save=lambda rows: (record.update(throughput=rows), save()),
        )
        record["accuracy"] = accuracy(ref, ["rnea-pallas"])
        save()
        record["throughput"] += throughput(
            [
                ("rnea-pallas", "energy", [10**7]),
                ("rnea", "energy", [10**6]),
                ("rnea", "value_and_grad", [10**5]),
            ]
        )
        save()
        print(f"wrote {path}")
        return
    record["accuracy"] = accuracy(ref, ["rnea-pallas", "rnea"])
    save()
    record["c_mujoco_loop"] = c_mujoco_baseline(2 if args.smoke else 20)
    save()
    big = [10**6, 10**7, 10**3, 10**4, 10**5]  # the targets' sizes first: device time is short
    if args.smoke:  # a check of this script on the CPU: tiny sizes, interpreted kernel
        big = [8, 16]
    record["throughput"] = throughput([("rnea-pallas", "energy", big)])
    save()
    record["throughput"] += throughput([("rnea-pallas", "value_and_grad", big)])
    save()
    record["throughput"] += throughput(
        [("rnea", "energy", big[:1] + big[-1:]), ("rnea", "value_and_grad", big[-1:])]
    )
    save()
    configs, grads = [(256, 4), (64, 2), (256, 8)], [(64, 2)]
    if args.quick or args.smoke:
        configs = configs[:1]
    plan = [(b, w, False) for b, w in configs] + [(b, w, True) for b, w in grads]
    n_fwd, n_bwd = (16, 16) if args.smoke else (1 << 20, 1 << 18)
    record["sweep"] = sweep(plan, n_fwd=n_fwd, n_bwd=n_bwd)
    save()
    record["throughput"] += throughput([("mjx", "energy", big[2:3])])
    save()
    print(f"wrote {path}")


def accuracy_only(args) -> None:
    """The float32 checks alone (step 1 of ``gpu``), one backend after another, the record saved
    after each."""
    info = run_info()
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    ref = json.loads(pathlib.Path(args.reference).read_text())
    record = {
        **info,
        "reference": {k: ref[k] for k in ("date_utc", "command", "versions", "device")},
        "accuracy": [],
        "wall_s": {},
    }
    for backend in args.backends.split(","):
        t0 = time.perf_counter()
        record["accuracy"] += accuracy(ref, [backend])
        record["wall_s"][backend] = time.perf_counter() - t0
        write_json_atomic(path, record)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reference")
    r.add_argument("--out", required=True)
    r.add_argument("--n-random", type=int, default=24)
    r.add_argument("--n-corners", type=int, default=24)
    r.add_argument("--n-grad", type=int, default=8)
    r.set_defaults(fn=reference)
    g = sub.add_parser("gpu")
    g.add_argument("--reference", required=True)
    g.add_argument("--out", required=True)
    g.add_argument("--quick", action="store_true", help="fewer kernel settings in the sweep")
    g.add_argument("--lean", action="store_true", help="accuracy and the targets' rows only")
    g.add_argument("--smoke", action="store_true", help="tiny sizes: check the script on a CPU")
    g.set_defaults(fn=gpu)
    a = sub.add_parser("accuracy", help="the float32 checks alone")
    a.add_argument("--reference", required=True)
    a.add_argument("--out", required=True, help="the JSON record")
    a.add_argument("--backends", default="rnea-pallas,rnea")
    a.set_defaults(fn=accuracy_only)
    p = sub.add_parser("profile")
    p.add_argument("--batch", type=int, default=1 << 16)
    p.set_defaults(fn=profile)
    args = parser.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
