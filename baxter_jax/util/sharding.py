"""Data parallelism over candidate batches: one mesh axis "batch" over every device in use.

Candidates are independent, so a batch of rows (n, ...) is split evenly over the devices of a
1-D mesh and every device evaluates its own rows; nothing but the inputs and outputs crosses
devices. :class:`baxter_jax.Evaluator` does this by itself whenever several devices are visible
(``Evaluator(devices=...)`` picks them; one device changes nothing): its host entry points
(``evaluate``, ``energy_and_grad``) place each chunk with :func:`shard_batch`, and the jitted
objective of :func:`baxter_jax.problem.make_problem` (which the GA, CMA-ES and multistart
optimizers call inside their jitted steps) constrains each chunk's rows to
:func:`batch_sharding`. Chunks are padded (by repeating their last row) to a multiple of the
device count, and the padding is dropped from the results.

Multi-host use. Every host runs the same command with the same inputs, after calling
:func:`distributed_init` (before any other JAX work) with the coordinator's address, the number
of processes and its own process id::

    # host 0                                       # host 1
    JAX_COORDINATOR_ADDRESS=10.0.0.1:1234 \\        JAX_COORDINATOR_ADDRESS=10.0.0.1:1234 \\
    JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \\         JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 \\
    python run.py                                  python run.py

Then ``jax.devices()`` lists the global devices (all hosts), the default :func:`batch_mesh` spans
them, each host feeds the rows that live on its own devices (:func:`shard_batch`), and
:func:`gather_batch` returns the full result on every host. On SLURM, Open MPI or Cloud TPU
``jax.distributed.initialize()`` without arguments detects these values itself.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from baxter_jax.util.batching import chunk_rows, pad_to_multiple

__all__ = [
    "AXIS",
    "batch_mesh",
    "batch_sharding",
    "chunk_rows",
    "distributed_init",
    "gather_batch",
    "pad_to_multiple",
    "shard_batch",
]

AXIS = "batch"
ENV_COORDINATOR, ENV_PROCESSES, ENV_PROCESS_ID = (
    "JAX_COORDINATOR_ADDRESS",
    "JAX_NUM_PROCESSES",
    "JAX_PROCESS_ID",
)


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis "batch" over ``devices`` (default: ``jax.devices()``, all hosts)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("batch_mesh needs at least one device, got an empty sequence")
    if len(set(devices)) != len(devices):
        raise ValueError(f"batch_mesh got a device more than once: {devices}")
    return Mesh(np.array(devices, dtype=object), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Rows (leading axis) split evenly over the mesh's "batch" axis, other axes whole."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def shard_batch(x: np.ndarray | jax.Array, mesh: Mesh) -> tuple[jax.Array, int]:
    """Place rows of x (n, ...) across the mesh's "batch" axis; returns (array, n).

    Rows are padded to a multiple of the mesh size first (:func:`pad_to_multiple`); results of
    computations on the array keep the padding until :func:`gather_batch` drops it. On several
    hosts every process passes the same full x and contributes the rows of its own devices.
    """
    x, n = pad_to_multiple(x, mesh.size)
    sharding = batch_sharding(mesh)
    if mesh.is_multi_process:
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index]), n
    return jax.device_put(x, sharding), n


def gather_batch(x: jax.Array, n: int | None = None) -> np.ndarray:
    """The first n rows (all rows if None) of a batch-sharded array as numpy, on every host."""
    host = (
        np.asarray(x)
        if x.is_fully_addressable
        else np.asarray(multihost_utils.process_allgather(x, tiled=True))
    )
    return host if n is None else host[:n]


def _env_int(name: str, value: int | None) -> int | None:
    if value is not None or os.environ.get(name) in (None, ""):
        return value
    text = os.environ[name]
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {text!r}") from None


def distributed_init(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    local_device_ids: Sequence[int] | None = None,
    timeout_s: int = 300,
) -> bool:
    """Join a multi-host JAX job (``jax.distributed.initialize``); a no-op for one process.

    Call it on every host before any other JAX work (see the module docstring). Each argument
    falls back to an environment variable: ``JAX_COORDINATOR_ADDRESS`` ("host:port" of process
    0, which serves the coordinator there), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (dense ids
    0 .. num_processes - 1). With neither a process count nor an address, or with one process,
    there is nothing to join and it returns False; otherwise it initializes and returns True.
    ``local_device_ids`` restricts the devices this process uses (default: all local devices);
    ``timeout_s`` bounds the wait for the other processes.

    Raises ValueError for a missing or out-of-range value, naming it and the expected range.
    """
    address = coordinator_address or os.environ.get(ENV_COORDINATOR) or None
    count = _env_int(ENV_PROCESSES, num_processes)
    pid = _env_int(ENV_PROCESS_ID, process_id)
    for name, value, low in (("num_processes", count, 1), ("process_id", pid, 0)):
        integer = isinstance(value, int | np.integer) and not isinstance(value, bool)
        if value is not None and not (integer and value >= low):
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if count is None and address is None:
        return False
    if count is None:
        raise ValueError(
            f"coordinator_address {address!r} given without num_processes (or {ENV_PROCESSES})"
        )
    if pid is not None and pid >= count:
        raise ValueError(f"process_id must be in [0, {count - 1}], got {pid}")
    if count == 1:
        return False
    if address is None or pid is None:
        missing = [
            n for n, v in (("coordinator_address", address), ("process_id", pid)) if v is None
        ]
        raise ValueError(
            f"{count} processes need {' and '.join(missing)} (arguments or environment)"
        )
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(
            f"coordinator_address must be 'host:port' with port 1..65535, got {address!r}"
        )
    jax.distributed.initialize(
        address,
        num_processes=int(count),
        process_id=int(pid),
        local_device_ids=None if local_device_ids is None else list(local_device_ids),
        initialization_timeout=int(timeout_s),
    )
    return True
