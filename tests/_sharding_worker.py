"""Subprocess side of tests/test_sharding.py: one JAX process with a forced host device count.

JAX fixes its device count when it first initializes, and the test session already has, so each
multi-device check runs here: ``python tests/_sharding_worker.py MODE OUT.json [ARGS]`` with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set by the caller. Modes:

- ``reference``: one device; the single-device numbers (evaluate, and energy_and_grad in
  float64, with ``PER_DEVICE`` rows per chunk; the GA run);
- ``sharded CHUNK [float32] [float64] [ga]``: every visible device, chunks of CHUNK rows
  (PER_DEVICE per device); the same numbers for the dtypes named, where the chunk outputs live,
  the partitioned HLO of the problem and, with ``ga``, the GA run;
- ``multihost ADDRESS NUM_PROCESSES PROCESS_ID``: joins a multi-process job through
  ``distributed_init`` and evaluates across every process's devices.

Writes a JSON object of plain floats (exact for float64 and float32) to OUT.json.
"""

from __future__ import annotations

import json
import re
import sys
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from baxter_jax import Evaluator  # the x64 switch above comes first
from baxter_jax.energy import Task
from baxter_jax.problem import make_problem
from baxter_jax.studies.optimization import optimize
from baxter_jax.util import sharding

N_ROWS = 50  # divisible by neither 3 nor 4 devices
PER_DEVICE = 8  # rows per device per chunk: XLA:CPU's rounding depends on a chunk's row count
TASK = Task(n_samples=41)  # 41: the smallest grid that resolves the nominal move (12 deg a step)


def coefficients() -> tuple[np.ndarray, np.ndarray]:
    """The fixed test batch inside the paper box, B (N_ROWS, 7), C (N_ROWS, 7)."""
    rng = np.random.default_rng(7)
    return rng.uniform(0.0089, 0.0245, (N_ROWS, 7)), rng.uniform(2.4, 4.0, (N_ROWS, 7))


def numbers(evaluator: Evaluator, gradient: bool) -> dict[str, list]:
    """evaluate (every report field) and, if asked, energy_and_grad of the test batch."""
    B, C = coefficients()
    report = evaluator.evaluate(B, C)
    out = {f"evaluate.{k}": np.asarray(v).tolist() for k, v in report._asdict().items()}
    if gradient:
        for k, v in zip(("energy", "dE_dB", "dE_dC"), evaluator.energy_and_grad(B, C)):
            out[f"grad.{k}"] = np.asarray(v).tolist()
    return out


def ga(evaluator: Evaluator) -> dict[str, object]:
    """The short GA run of the study's settings (population 40, 600 evaluations)."""
    best = optimize(
        "ga",
        "paper",
        seed=0,
        budget=600,
        options={"population_size": 40},
        evaluator=evaluator,
        progress=False,
    )
    return {k: best[k] for k in ("best_energy_J", "B", "C", "evaluations")}


def watch_chunk_outputs() -> list[jax.Array]:
    """Record every jitted chunk output that the Evaluator gathers (they keep their sharding)."""
    seen: list[jax.Array] = []
    gather = sharding.gather_batch

    def spy(x: jax.Array, n: int | None = None) -> np.ndarray:
        seen.append(x)
        return gather(x, n)

    sharding.gather_batch = spy
    return seen


def layout(x: jax.Array) -> dict[str, object]:
    """Where a batch array lives: devices of its sharding, rows per shard, rows in all."""
    return {
        "devices": len(x.sharding.device_set),
        "shard_devices": len({s.device for s in x.addressable_shards}),
        "shard_rows": sorted({s.data.shape[0] for s in x.addressable_shards}),
        "rows": x.shape[0],
    }


def partitioned_hlo(evaluator: Evaluator, chunk: int) -> dict[str, object]:
    """Shapes in the compiled HLO of the problem's jitted objective (as an optimizer step runs it)."""
    problem = make_problem("paper", evaluator)
    B, C = coefficients()
    text = jax.jit(problem.fun).lower(np.concatenate([B, C], axis=1)).compile().as_text()
    dtype = {"float32": "f32", "float64": "f64"}[evaluator.dtype]
    state = f"{dtype}[{{rows}},{TASK.n_samples},7]"  # per-time-sample joint states of a chunk
    partitions = re.search(r"num_partitions=(\d+)", text)
    return {
        "num_partitions": int(partitions.group(1)) if partitions else 1,
        "per_device_shape": state.format(rows=chunk // len(jax.devices())) in text,
        "whole_chunk_shape": state.format(rows=chunk) in text,
    }


def main(mode: str, out_path: str, *args: str) -> None:
    warnings.simplefilter("ignore")  # the random batch leaves the box by a hair on some joints
    out: dict[str, object] = {}
    if mode == "multihost":  # before anything that starts the XLA backend
        address, count, pid = args[0], int(args[1]), int(args[2])
        out["joined"] = sharding.distributed_init(address, count, pid, timeout_s=60)
    out["devices"] = len(jax.devices())
    if mode == "reference":
        for dtype in ("float32", "float64"):
            evaluator = Evaluator(
                TASK, dtype=dtype, chunk_size=PER_DEVICE, grad_chunk_size=PER_DEVICE
            )
            out[dtype] = numbers(evaluator, gradient=dtype == "float64")
        out["ga"] = ga(Evaluator(TASK, dtype="float64"))
    elif mode == "sharded":
        chunk, flags = int(args[0]), args[1:]
        seen = watch_chunk_outputs()
        for dtype in ("float32", "float64"):
            if dtype in flags:
                evaluator = Evaluator(TASK, dtype=dtype, chunk_size=chunk, grad_chunk_size=chunk)
                out[dtype] = numbers(evaluator, gradient=dtype == "float64")
        out["device_count"] = evaluator.settings()["device_count"]
        out["layouts"] = [layout(x) for x in seen]
        out["hlo"] = partitioned_hlo(evaluator, chunk)
        if "ga" in flags:
            out["ga"] = ga(Evaluator(TASK, dtype="float64"))
    elif mode == "multihost":
        out["processes"] = jax.process_count()
        out["local_devices"] = len(jax.local_devices())
        evaluator = Evaluator(TASK, dtype="float64")
        out["device_count"] = evaluator.settings()["device_count"]
        out["float64"] = numbers(evaluator, gradient=False)
    else:
        raise ValueError(f"unknown mode {mode!r}; expected reference, sharded or multihost")
    with open(out_path, "w") as fh:
        json.dump(out, fh)


if __name__ == "__main__":
    main(*sys.argv[1:])
