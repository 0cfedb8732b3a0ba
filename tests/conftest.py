"""Test-wide setup: float64 JAX (exactness claims are float64; float32 paths cast explicitly)."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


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
