"""Throughput benchmark: batched energy evaluation vs the C MuJoCo `mj_inverse` loop, same run.

Each row times `Evaluator.evaluate` (or `energy_and_grad`) end to end, as a user calls it: input
checks, host-to-device copies, every chunk, and the copy back. The first call of each shape is
timed separately as compile time. Results go to a JSON file with the device, versions and command.
"""

from __future__ import annotations

import pathlib
import re
import time
import warnings

import jax
import mujoco
import numpy as np

from baxter_jax import params
from baxter_jax.energy import Evaluator
from baxter_jax.physics.model import mj_model
from baxter_jax.util.info import run_info
from baxter_jax.util.io import write_json_atomic


def _random_batch(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    b_lo, b_hi, c_lo, c_hi = params.box_bounds("paper")
    rng = np.random.default_rng(seed)
    return rng.uniform(b_lo, b_hi, (n, 7)), rng.uniform(c_lo, c_hi, (n, 7))


def _timed(fn, *args, min_seconds: float = 1.0, max_repeats: int = 5) -> tuple[float, float]:
    """(first-call seconds, best seconds of the repeats after it)."""
    t0 = time.perf_counter()
    fn(*args)
    first = time.perf_counter() - t0
    best, spent, repeats = float("inf"), 0.0, 0
    while repeats < max_repeats and (repeats == 0 or spent < min_seconds):
        t0 = time.perf_counter()
        fn(*args)
        dt = time.perf_counter() - t0
        best, spent, repeats = min(best, dt), spent + dt, repeats + 1
    return first, best


def _peak_memory_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def c_mujoco_baseline(n_trajectories: int, n_samples: int = params.N_SAMPLES) -> dict:
    """Trajectories/s of a Python loop over C MuJoCo `mj_inverse` (one core), energy included."""
    ev = Evaluator(dtype="float64" if jax.config.jax_enable_x64 else "float32")
    B, C = _random_batch(n_trajectories, seed=1)
    states = ev.trajectory(B, C)
    m = mj_model()
    d = mujoco.MjData(m)
    dt = ev.task.t_final_s / (n_samples - 1)
    t0 = time.perf_counter()
    energies = []
    for k in range(n_trajectories):
        tau = np.empty((n_samples, 7))
        q, qd, qdd = states["q_rad"][k], states["qd_rad_s"][k], states["qdd_rad_s2"][k]
        for i in range(n_samples):
            d.qpos[:], d.qvel[:], d.qacc[:] = q[i], qd[i], qdd[i]
            mujoco.mj_inverse(m, d)
            tau[i] = d.qfrc_inverse
        power = np.abs(tau * qd)
        energies.append(dt * (power.sum() - 0.5 * (power[0].sum() + power[-1].sum())))
    wall = time.perf_counter() - t0
    return {
        "backend": "c-mujoco-loop",
        "dtype": "float64",
        "batch": n_trajectories,
        "wall_s": wall,
        "trajectories_per_s": n_trajectories / wall,
        "points_per_s": n_trajectories * n_samples / wall,
    }


def run_benchmark(
    *,
    batches: list[int],
    backends: list[str],
    dtype: str = "float32",
    chunk_size: int | None = None,
    grad_chunk_size: int | None = None,
    grad_mode: str = "reverse",
    grad_batches: list[int] | None = None,
    baseline_trajectories: int = 20,
    out_dir: str | pathlib.Path = "benchmarks/results",
) -> pathlib.Path:
    """Time every backend at every batch size (and value+gradient), plus the C MuJoCo loop."""
    rows: list[dict] = []
    path = _record_path(out_dir, dtype)
    baseline = c_mujoco_baseline(baseline_trajectories)
    rows.append(baseline)
    print(
        f"C MuJoCo mj_inverse loop: {baseline['trajectories_per_s']:.4g} traj/s "
        f"{baseline['points_per_s']:.4g} points/s",
        flush=True,
    )
    _write(path, rows)
    for backend in backends:
        ev = Evaluator(
            backend=backend,
            dtype=dtype,
            chunk_size=chunk_size,
            grad_chunk_size=grad_chunk_size,
            grad_mode=grad_mode,
        )
        kinds = [
            ("energy", batches, ev.evaluate, ev.chunk_size),
            ("value_and_grad", grad_batches or [], ev.energy_and_grad, ev.grad_chunk_size),
        ]
        for kind, sizes, fn, chunk in kinds:
            for n in sizes:
                B, C = _random_batch(n)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    first, best = _timed(fn, B, C)
                row = {
                    "backend": backend,
                    "kind": kind,
                    "dtype": dtype,
                    "batch": n,
                    "chunk_size": chunk,
                    "grad_mode": grad_mode if kind == "value_and_grad" else None,
                    "first_call_s": first,
                    "wall_s": best,
                    "trajectories_per_s": n / best,
                    "points_per_s": n * ev.task.n_samples / best,
                    "peak_device_bytes": _peak_memory_bytes(),
                }
                rows.append(row)
                print(
                    f"{backend:>9} {kind:>14} {dtype} batch {n:>8}: {row['trajectories_per_s']:10.4g} traj/s "
                    f"{row['points_per_s']:10.4g} points/s (first call {first:.2f} s)",
                    flush=True,
                )
                _write(path, rows)
    print(f"wrote {path}")
    return path


def _record_path(out_dir: str | pathlib.Path, dtype: str) -> pathlib.Path:
    info = run_info()
    kind = re.sub(r"[^A-Za-z0-9]+", "-", str(info["device"]["device_kind"])).strip("-").lower()
    stamp = str(info["date_utc"])[:19].replace(":", "").replace("-", "")
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir / f"throughput-{kind}-{dtype}-{stamp}.json"


def _write(path: pathlib.Path, rows: list[dict]) -> None:
    """(Re)write the record after every row, so an interrupted run keeps what it measured."""
    record = {
        **run_info(),
        "n_samples": params.N_SAMPLES,
        "t_final_s": params.T_FINAL_S,
        "rows": rows,
    }
    write_json_atomic(path, record)
