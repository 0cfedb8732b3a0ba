"""Test-wide setup: float64 JAX (exactness claims are float64; float32 paths cast explicitly),
and one persistent compilation cache for the whole session.

The suite compiles the same XLA programs many times over: every test that builds its own
`Evaluator` or problem, both pytest-xdist workers and the subprocesses of the CLI, fault and
sharding tests trace afresh. One JAX compilation cache, in a new temporary folder per session
(so no run ever reads a program from an earlier one), shared through the environment by the
workers (started after this module is imported by the controller) and every subprocess, turns the
repeats into cache reads. Tests that count compilations count cache hits apart
(`baxter_jax.util.compilation`); the CLI's own cache variable points at the same folder.
"""

import os
import shutil
import tempfile

_OWN_CACHE = "BAXTER_JAX_TEST_CACHE" not in os.environ  # the controller, or a run without xdist
if _OWN_CACHE:
    os.environ["BAXTER_JAX_TEST_CACHE"] = tempfile.mkdtemp(prefix="baxter-jax-tests-jax-cache-")
for _name in ("BAXTER_JAX_CACHE", "JAX_COMPILATION_CACHE_DIR"):
    os.environ[_name] = os.environ["BAXTER_JAX_TEST_CACHE"]
_MIN_COMPILE_S = 0.5  # programs that compile faster are not worth a file
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(_MIN_COMPILE_S)

import jax  # after the cache's environment
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["BAXTER_JAX_TEST_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", _MIN_COMPILE_S)


def pytest_unconfigure(config):
    if _OWN_CACHE:  # the process that made the session's cache removes it
        shutil.rmtree(os.environ["BAXTER_JAX_TEST_CACHE"], ignore_errors=True)


def rel_err(x, ref) -> float:
    """docs/cost-and-constraints.md#tolerances: ||x - ref||_inf / ||ref||_inf."""
    x, ref = np.asarray(x), np.asarray(ref)
    if np.array_equal(x, ref):
        return 0.0  # also covers two zero vectors, where the ratio is 0/0
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(20261213)


@pytest.fixture(scope="session")
def mjx64():
    from baxter_jax import Evaluator

    return Evaluator(backend="mjx", dtype="float64")


@pytest.fixture(scope="session")
def lagrange64():
    from baxter_jax import Evaluator

    return Evaluator(backend="lagrange", dtype="float64")


def random_coefficients(rng, n: int, preset: str = "paper"):
    """n uniform draws from a preset's box (the study's Eqs. 19-20), (n, 7) each."""
    from baxter_jax import box_bounds

    b_lo, b_hi, c_lo, c_hi = box_bounds(preset)
    return rng.uniform(b_lo, b_hi, (n, 7)), rng.uniform(c_lo, c_hi, (n, 7))
