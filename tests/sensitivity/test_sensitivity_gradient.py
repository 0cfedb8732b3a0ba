"""Gradient-based sensitivity (DGSM): analytic statistics, exact gradients, the S_T bound."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from baxter_jax.sensitivity import batched_value_and_grad, gradient_sensitivity
from baxter_jax.sensitivity.analytic import (
    ISHIGAMI_LOWER,
    ISHIGAMI_UPPER,
    ishigami,
    ishigami_dgsm,
    ishigami_indices,
    linear_indices,
)

C = np.array([2.0, -0.5, 1.5])
LO = np.array([0.5, 1.0, -2.0])
HI = np.array([2.0, 3.0, -1.0])


def _linear_batched(x):
    x = np.asarray(x)
    return x @ C, np.broadcast_to(C, x.shape).copy()


def test_linear_exact():
    res = gradient_sensitivity(_linear_batched, LO, HI, 256, names=["a", "b", "c"])
    np.testing.assert_allclose(res.dgsm, C**2, rtol=1e-12)
    np.testing.assert_allclose(res.raw.mean, C, rtol=1e-12)
    np.testing.assert_allclose(res.raw.mean_abs, np.abs(C), rtol=1e-12)
    np.testing.assert_allclose(res.raw.std, 0.0, atol=1e-12)
    np.testing.assert_allclose(res.raw.quantiles, np.tile(C, (5, 1)), rtol=1e-12)
    # bound = 12 / pi^2 * S_Ti (up to the sampled variance) and bounds S_Ti
    s_t = linear_indices(C, LO, HI)
    np.testing.assert_allclose(res.total_index_bound, 12 / np.pi**2 * s_t, rtol=0.02)
    assert np.all(res.total_index_bound >= s_t)


def _quadratic(x):
    return jnp.sum(jnp.asarray(C) * x**2)


@pytest.mark.parametrize("method", ["sobol", "uniform"])
def test_quadratic_analytic_stats(method):
    # f = sum c_i x_i^2, df/dx_i = 2 c_i x_i with x_i ~ U(a_i, b_i)
    n = 2**13
    scale = np.array([10.0, 1.0, 0.1])
    res = gradient_sensitivity(
        _quadratic, LO, HI, n, scalar=True, method=method, scale=scale, chunk_size=3000
    )
    rtol = 2e-3 if method == "sobol" else 3e-2
    a, b = LO, HI
    nu = 4 * C**2 * (a**2 + a * b + b**2) / 3
    np.testing.assert_allclose(res.dgsm, nu, rtol=rtol)
    np.testing.assert_allclose(res.raw.mean, C * (a + b), rtol=rtol)
    np.testing.assert_allclose(res.raw.mean_abs, np.abs(C * (a + b)), rtol=rtol)  # no sign change
    np.testing.assert_allclose(res.raw.std, 2 * np.abs(C) * (b - a) / np.sqrt(12), rtol=3 * rtol)
    for level in (0.05, 0.5, 0.95):
        lvl = np.where(C > 0, level, 1 - level)  # a negative c flips the order
        np.testing.assert_allclose(
            res.raw.quantile(level), 2 * C * (a + lvl * (b - a)), rtol=rtol, atol=1e-3
        )
    # derivative w.r.t. u = x * scale is grad / scale
    np.testing.assert_allclose(res.scaled.mean, res.raw.mean / scale, rtol=1e-12)
    np.testing.assert_allclose(res.scaled.quantiles, res.raw.quantiles / scale, rtol=1e-12)
    assert res.dgsm_stderr.shape == (3,) and np.all(res.dgsm_stderr > 0)


def test_gradients_match_central_differences():
    res = gradient_sensitivity(
        ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 64, scalar=True, keep_samples=True, seed=4
    )
    x = res.points
    h = 1e-6
    fd = np.stack(
        [(ishigami(x + h * e) - ishigami(x - h * e)) / (2 * h) for e in np.eye(3)], axis=1
    )
    scale = np.abs(fd).max()
    np.testing.assert_allclose(res.gradients, fd, rtol=1e-4, atol=1e-4 * scale)
    np.testing.assert_allclose(res.values, ishigami(x), rtol=1e-5, atol=1e-5)


def test_ishigami_dgsm_and_bound():
    res = gradient_sensitivity(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 2**13, scalar=True)
    np.testing.assert_allclose(res.dgsm, ishigami_dgsm(), rtol=0.02)
    _, s_t = ishigami_indices()
    assert np.all(res.total_index_bound >= s_t), (res.total_index_bound, s_t)


def test_batched_and_scalar_modes_agree_and_key_seed():
    key = jax.random.key(0)
    vg = batched_value_and_grad(ishigami)
    r1 = gradient_sensitivity(vg, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 128, seed=key)
    r2 = gradient_sensitivity(
        ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 128, seed=key, scalar=True, chunk_size=50
    )
    np.testing.assert_allclose(r1.dgsm, r2.dgsm, rtol=1e-6)
    np.testing.assert_allclose(r1.raw.quantiles, r2.raw.quantiles, rtol=1e-6, atol=1e-6)


def test_to_dict_is_json_ready():
    res = gradient_sensitivity(
        _linear_batched, LO, HI, 32, scale=[1.0, 2.0, 3.0], keep_samples=True
    )
    d = json.loads(json.dumps(res.to_dict()))
    assert d["scaled"]["mean"] == pytest.approx((C / [1.0, 2.0, 3.0]).tolist())
    assert "gradients" not in d
    d2 = gradient_sensitivity(_linear_batched, LO, HI, 32).to_dict()
    assert d2["scaled"] is None


def test_bad_input():
    with pytest.raises(ValueError, match="lower < upper"):
        gradient_sensitivity(_linear_batched, HI, LO, 32)
    with pytest.raises(ValueError, match=">= 2"):
        gradient_sensitivity(_linear_batched, LO, HI, 1)
    with pytest.raises(ValueError, match="scale must have shape"):
        gradient_sensitivity(_linear_batched, LO, HI, 32, scale=[1.0, 2.0])
    with pytest.raises(ValueError, match="positive"):
        gradient_sensitivity(_linear_batched, LO, HI, 32, scale=[1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="method"):
        gradient_sensitivity(_linear_batched, LO, HI, 32, method="lhs")
    with pytest.raises(ValueError, match="quantiles"):
        gradient_sensitivity(_linear_batched, LO, HI, 32, quantiles=[0.5, 1.5])
    with pytest.raises(ValueError, match="gradients of shape"):
        gradient_sensitivity(lambda x: (x @ C, x[:, :2]), LO, HI, 32)
    with pytest.raises(ValueError, match="pair"):
        gradient_sensitivity(lambda x: x @ C, LO, HI, 32)
    with pytest.raises(ValueError, match=r"grad f\(x\) is not finite"):
        gradient_sensitivity(lambda x: (x @ C, np.full(x.shape, np.nan)), LO, HI, 32)
    with pytest.raises(ValueError, match="constant"):
        gradient_sensitivity(lambda x: 0.0 * jnp.sum(x), LO, HI, 32, scalar=True)
