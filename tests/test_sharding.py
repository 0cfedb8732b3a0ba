"""Data parallelism over candidate batches (baxter_jax.util.sharding) on forced CPU host devices.

The helpers and `distributed_init`'s validation run in this process (one device). Everything
with several devices runs in subprocesses (tests/_sharding_worker.py): JAX fixes its device count
when it starts, so each one sets ``--xla_force_host_platform_device_count`` before importing JAX.
They all start together (one module fixture) and are compared here:

- ``reference``: 1 device; ``sharded4``: 4 devices, chunks of 32 rows; ``sharded3``: 3 devices,
  chunks of 24 rows; ``multihost0/1``: two processes of 2 devices each joined by
  ``distributed_init`` (4 global devices); the test batch of 50 rows divides by none of them.
- Every configuration runs 8 rows per device per chunk, and the reference runs chunks of 8 rows:
  XLA:CPU rounds differently for different row counts (one device, float32: chunks of 8 vs 32
  rows differ by 1.2e-6 in dE/dC), so the reference must match the rows per device, not the
  chunk. With that, the sharded numbers equal the single-device ones to the last bit; the
  tolerances asserted are relative errors as docs/cost-and-constraints.md#tolerances defines them.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

from baxter_jax import Evaluator
from baxter_jax.util import sharding

WORKER = Path(__file__).with_name("_sharding_worker.py")
TIMEOUT_S = 600
TOLERANCE = {"float32": 1e-6, "float64": 1e-12}
FLOAT_FIELDS = (
    "evaluate.energy_J",
    "evaluate.energy_per_joint_J",
    "evaluate.peak_abs_torque_Nm",
    "evaluate.peak_abs_velocity_rad_s",
    "evaluate.arrival_error_deg",
)
FLAG_FIELDS = ("evaluate.torque_limit_ok", "evaluate.velocity_limit_ok", "evaluate.arrival_ok")
GRAD_FIELDS = ("grad.energy", "grad.dE_dB", "grad.dE_dC")
SHARDED = {"sharded4": (4, "float32"), "sharded3": (3, "float64")}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(n_devices: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    flags = [
        f
        for f in env.get("XLA_FLAGS", "").split()
        if not f.startswith("--xla_force_host_platform_device_count")
    ]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={n_devices}"])
    env["JAX_PLATFORMS"] = "cpu"
    return env


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict]:
    """Start every worker at once (they share the cores), wait, and read their JSON results."""
    tmp = tmp_path_factory.mktemp("sharding")
    address = f"127.0.0.1:{_free_port()}"
    jobs = {
        "reference": (1, ["reference"]),
        "sharded4": (4, ["sharded", "32", "float32", "ga"]),
        "sharded3": (3, ["sharded", "24", "float64"]),
        "multihost0": (2, ["multihost", address, "2", "0"]),
        "multihost1": (2, ["multihost", address, "2", "1"]),
    }
    procs = {}
    for name, (n_devices, (mode, *args)) in jobs.items():
        cmd = [sys.executable, str(WORKER), mode, str(tmp / f"{name}.json"), *args]
        procs[name] = subprocess.Popen(
            cmd, env=_env(n_devices), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
    logs = {}
    try:
        for name, proc in procs.items():
            logs[name] = proc.communicate(timeout=TIMEOUT_S)[0]
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
    failed = [n for n, p in procs.items() if p.returncode != 0]
    assert not failed, "\n".join(f"{n} failed:\n{logs.get(n, '')[-3000:]}" for n in failed)
    return {name: json.loads((tmp / f"{name}.json").read_text()) for name in jobs}


# ---- helpers, in this process ----------------------------------------------------------------


def test_pad_to_multiple_repeats_the_last_row():
    x = np.arange(10.0).reshape(5, 2)
    padded, n = sharding.pad_to_multiple(x, 4)
    assert n == 5 and isinstance(padded, np.ndarray) and padded.shape == (8, 2)
    np.testing.assert_array_equal(padded[:5], x)
    np.testing.assert_array_equal(padded[5:], np.repeat(x[-1:], 3, axis=0))
    same, n = sharding.pad_to_multiple(x, 5)
    assert same is x and n == 5
    traced = jax.jit(lambda y: sharding.pad_to_multiple(y, 3)[0])(jnp.asarray(x))
    assert isinstance(traced, jax.Array)
    np.testing.assert_array_equal(traced, sharding.pad_to_multiple(x, 3)[0])
    with pytest.raises(ValueError, match="positive integer k"):
        sharding.pad_to_multiple(x, 0)
    with pytest.raises(ValueError, match="at least one row"):
        sharding.pad_to_multiple(x[:0], 2)


@pytest.mark.parametrize(
    ("n", "chunk", "devices", "rows"),
    [
        (50, 32, 1, 32),
        (5, 32, 1, 5),
        (50, 32, 4, 32),
        (50, 32, 3, 30),  # rounded down: the chunk size bounds the memory
        (5, 32, 4, 8),  # a small batch: rounded up to one row per device and more
        (50, 2, 4, 4),  # a chunk smaller than the device count: one row per device
    ],
)
def test_chunk_rows(n, chunk, devices, rows):
    assert sharding.chunk_rows(n, chunk, devices) == rows


@pytest.mark.parametrize(
    ("n", "chunk", "rows"),
    [
        (1, 8192, 64),  # a record on a GPU: 64 rows, not a chunk of 8192
        (64, 8192, 64),
        (65, 8192, 128),
        (5000, 8192, 8192),
        (8193, 8192, 16384),  # beyond one chunk: whole chunks
        (1, 32, 32),  # the CPU's chunk is below the smallest bucket: whole chunks, as before
        (33, 32, 64),
    ],
)
def test_bucket_rows(n, chunk, rows):
    from baxter_jax.util.batching import bucket_rows

    assert bucket_rows(n, chunk) == rows
    with pytest.raises(ValueError, match="positive row count"):
        bucket_rows(0, chunk)


def test_evaluate_rows_of_a_few_rows_on_a_large_chunk():
    """A few rows padded to a bucket, not to the evaluator's chunk: the same numbers as the
    rows evaluated alone."""
    from baxter_jax.studies.common import evaluate_rows

    ev = Evaluator(dtype="float64", chunk_size=8192)
    rng = np.random.default_rng(3)
    B = rng.uniform(0.01, 0.02, (3, 7))
    C = rng.uniform(2.5, 3.5, (3, 7))
    rows = evaluate_rows(ev, B, C)
    for i in range(3):
        alone = ev.evaluate(B[i], C[i])
        np.testing.assert_allclose(rows.energy_J[i], alone.energy_J, rtol=1e-13)
        np.testing.assert_allclose(rows.peak_abs_torque_Nm[i], alone.peak_abs_torque_Nm, rtol=1e-13)


def test_batch_mesh_shard_and_gather_round_trip():
    mesh = sharding.batch_mesh()
    assert mesh.axis_names == ("batch",) and mesh.size == len(jax.devices())
    assert sharding.batch_sharding(mesh).spec == jax.sharding.PartitionSpec("batch")
    x = np.arange(21.0).reshape(3, 7)
    placed, n = sharding.shard_batch(x, mesh)
    assert n == 3 and placed.sharding == sharding.batch_sharding(mesh)
    np.testing.assert_array_equal(sharding.gather_batch(placed, n), x)
    with pytest.raises(ValueError, match="at least one device"):
        sharding.batch_mesh([])
    with pytest.raises(ValueError, match="more than once"):
        sharding.batch_mesh(jax.devices() * 2)


def test_evaluator_devices():
    assert Evaluator().mesh is None  # the plain single-device path
    assert Evaluator().settings()["device_count"] == len(jax.devices())
    explicit = Evaluator(devices=jax.devices()[:1])
    assert explicit.mesh.size == 1 and explicit.settings()["device_count"] == 1
    with pytest.raises(ValueError, match="at least one device"):
        Evaluator(devices=[])


@pytest.fixture
def no_distributed_env(monkeypatch):
    for name in (sharding.ENV_COORDINATOR, sharding.ENV_PROCESSES, sharding.ENV_PROCESS_ID):
        monkeypatch.delenv(name, raising=False)
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: calls.append((a, k)))
    return calls


def test_distributed_init_is_a_noop_for_one_process(no_distributed_env, monkeypatch):
    assert sharding.distributed_init() is False
    assert sharding.distributed_init(num_processes=1) is False
    assert sharding.distributed_init("10.0.0.1:1234", 1, 0) is False
    monkeypatch.setenv(sharding.ENV_PROCESSES, "1")
    assert sharding.distributed_init() is False
    assert no_distributed_env == []


def test_distributed_init_forwards_arguments_and_environment(no_distributed_env, monkeypatch):
    assert sharding.distributed_init("10.0.0.1:1234", 4, 3, local_device_ids=[0, 1], timeout_s=9)
    monkeypatch.setenv(sharding.ENV_COORDINATOR, "node0:5678")
    monkeypatch.setenv(sharding.ENV_PROCESSES, "2")
    monkeypatch.setenv(sharding.ENV_PROCESS_ID, "1")
    assert sharding.distributed_init()
    assert no_distributed_env == [
        (
            ("10.0.0.1:1234",),
            {"num_processes": 4, "process_id": 3, "local_device_ids": [0, 1]}
            | {"initialization_timeout": 9},
        ),
        (
            ("node0:5678",),
            {"num_processes": 2, "process_id": 1, "local_device_ids": None}
            | {"initialization_timeout": 300},
        ),
    ]


@pytest.mark.parametrize(
    ("kwargs", "env", "match"),
    [
        ({"coordinator_address": "10.0.0.1:1234"}, {}, "without num_processes"),
        ({"num_processes": 2, "process_id": 0}, {}, "need coordinator_address"),
        ({"coordinator_address": "10.0.0.1:1234", "num_processes": 2}, {}, "need process_id"),
        ({"num_processes": 2, "process_id": 2}, {}, r"process_id must be in \[0, 1\]"),
        ({"num_processes": 0}, {}, "num_processes must be an integer >= 1"),
        ({"num_processes": 2, "process_id": -1}, {}, "process_id must be an integer >= 0"),
        ({"num_processes": 1.5}, {}, "num_processes must be an integer"),
        ({"coordinator_address": "node0", "num_processes": 2, "process_id": 0}, {}, "host:port"),
        ({"coordinator_address": "node0:99999", "num_processes": 2, "process_id": 0}, {}, "port"),
        ({}, {"JAX_NUM_PROCESSES": "two"}, "JAX_NUM_PROCESSES must be an integer"),
    ],
)
def test_distributed_init_rejects_bad_values(no_distributed_env, monkeypatch, kwargs, env, match):
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(ValueError, match=match):
        sharding.distributed_init(**kwargs)
    assert no_distributed_env == []


# ---- several devices, in subprocesses --------------------------------------------------------


@pytest.mark.parametrize("name", SHARDED)
def test_sharded_evaluate_matches_one_device(runs, name):
    n_devices, dtype = SHARDED[name]
    got, ref = runs[name], runs["reference"]
    assert got["devices"] == got["device_count"] == n_devices and ref["devices"] == 1
    for field in FLOAT_FIELDS:
        assert rel_err(got[dtype][field], ref[dtype][field]) <= TOLERANCE[dtype], field
    for field in FLAG_FIELDS:
        assert got[dtype][field] == ref[dtype][field], field
    assert len(got[dtype]["evaluate.energy_J"]) == 50  # the padding is dropped


def test_sharded_energy_and_grad_matches_one_device(runs):
    """Value and reverse-mode gradient on 3 devices, in float64 only: gradient compiles are the
    slowest part of this file."""
    got, ref = runs["sharded3"]["float64"], runs["reference"]["float64"]
    dtype = "float64"
    for field in GRAD_FIELDS:
        assert rel_err(got[field], ref[field]) <= TOLERANCE[dtype], field
    assert np.shape(got["grad.dE_dB"]) == (50, 7)


@pytest.mark.parametrize("name", SHARDED)
def test_chunk_outputs_are_spread_over_the_devices(runs, name):
    n_devices, _ = SHARDED[name]
    layouts = runs[name]["layouts"]
    assert layouts  # evaluate and energy_and_grad gathered their chunk outputs
    for layout in layouts:
        assert layout["devices"] == layout["shard_devices"] == n_devices
        assert layout["shard_rows"] == [8] and layout["rows"] == 8 * n_devices


@pytest.mark.parametrize("name", SHARDED)
def test_optimizer_objective_compiles_partitioned(runs, name):
    """The jitted objective (what GA/CMA-ES/multistart steps call) is an SPMD program whose chunk
    body holds 8 rows per device, never the whole chunk."""
    hlo = runs[name]["hlo"]
    assert hlo == {
        "num_partitions": SHARDED[name][0],
        "per_device_shape": True,
        "whole_chunk_shape": False,
    }


def test_ga_on_four_devices_equals_one_device(runs):
    got, ref = runs["sharded4"]["ga"], runs["reference"]["ga"]
    assert got["evaluations"] == ref["evaluations"] == 600
    assert rel_err(got["best_energy_J"], ref["best_energy_J"]) <= 1e-12
    assert got["B"] == ref["B"] and got["C"] == ref["C"]


def test_two_processes_share_one_batch(runs):
    ref = runs["reference"]["float64"]
    for name in ("multihost0", "multihost1"):
        got = runs[name]
        assert got["joined"] is True and got["processes"] == 2 and got["local_devices"] == 2
        assert got["devices"] == got["device_count"] == 4
        for field in FLOAT_FIELDS:
            assert rel_err(got["float64"][field], ref[field]) <= TOLERANCE["float64"], field
        for field in FLAG_FIELDS:
            assert got["float64"][field] == ref[field], field
    assert runs["multihost0"]["float64"] == runs["multihost1"]["float64"]
