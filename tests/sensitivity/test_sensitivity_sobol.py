"""Sobol' indices: analytic test functions, agreement with SALib, bootstrap CIs, bad input."""

import json
import warnings
from functools import partial

import jax
import numpy as np
import pytest
from SALib.analyze import sobol as salib_sobol

from baxter_jax.sensitivity import sobol_analyze, sobol_design, sobol_indices
from baxter_jax.sensitivity.analytic import (
    ISHIGAMI_LOWER,
    ISHIGAMI_UPPER,
    ishigami,
    ishigami_indices,
    linear_indices,
    linear_model,
)


def test_ishigami_analytic_indices_values():
    s1, st = ishigami_indices()
    np.testing.assert_allclose(s1, [0.3139, 0.4424, 0.0], atol=1e-4)
    np.testing.assert_allclose(st, [0.5576, 0.4424, 0.2437], atol=1e-4)


def test_ishigami_indices_at_2_14():
    res = sobol_indices(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 2**14, seed=0)
    s1, st = ishigami_indices()
    np.testing.assert_allclose(res.first_order, s1, atol=0.01)
    np.testing.assert_allclose(res.total, st, atol=0.01)
    assert res.n_evaluations == 2**14 * 5
    assert res.names == ("x1", "x2", "x3")
    # the analytic values lie inside (or very near) the 95 % intervals
    assert np.all(res.first_order_ci[:, 0] - 0.005 <= s1)
    assert np.all(s1 <= res.first_order_ci[:, 1] + 0.005)
    np.testing.assert_allclose(res.total_ci[:, 1] - res.total_ci[:, 0], 2 * res.total_conf)


def test_jax_function_and_key_seed():
    f = jax.jit(ishigami)
    key = jax.random.key(3)
    res = sobol_indices(f, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 2**12, seed=key, chunk_size=1000)
    s1, st = ishigami_indices()
    np.testing.assert_allclose(res.first_order, s1, atol=0.03)
    np.testing.assert_allclose(res.total, st, atol=0.03)
    # same key, same design
    d1 = sobol_design(key, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 8)
    d2 = sobol_design(key, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 8)
    np.testing.assert_array_equal(d1.A, d2.A)


def test_linear_additive_model():
    c = np.array([1.0, -2.0, 0.5, 3.0])
    lo = np.array([0.0, -1.0, 2.0, 0.1])
    hi = np.array([1.0, 1.0, 5.0, 0.3])
    res = sobol_indices(partial(linear_model, coeffs=c), lo, hi, 2**13, seed=1)
    expected = linear_indices(c, lo, hi)
    np.testing.assert_allclose(res.first_order, expected, atol=0.01)
    np.testing.assert_allclose(res.total, expected, atol=0.01)
    np.testing.assert_allclose(expected.sum(), 1.0)


def test_design_structure():
    lo, hi = np.array([0.0, 10.0, -1.0]), np.array([1.0, 20.0, 1.0])
    des = sobol_design(5, lo, hi, 16)
    assert des.A.shape == (16, 3) and des.B.shape == (16, 3) and des.AB.shape == (3, 16, 3)
    for i in range(3):
        np.testing.assert_array_equal(des.AB[i][:, i], des.B[:, i])
        others = [k for k in range(3) if k != i]
        np.testing.assert_array_equal(des.AB[i][:, others], des.A[:, others])
    pts = des.points()
    assert pts.shape == (16 * 5, 3)
    assert np.all(pts >= lo) and np.all(pts < hi)
    f_a, f_b, f_ab = des.split(pts[:, 1])
    np.testing.assert_array_equal(f_a, des.A[:, 1])
    np.testing.assert_array_equal(f_b, des.B[:, 1])
    np.testing.assert_array_equal(f_ab[:, 2], des.AB[2][:, 1])


def _salib_order(f_a, f_b, f_ab):
    """Rows [f_A, f_AB_1..f_AB_d, f_B] for each base row, as SALib's samplers lay them out."""
    return np.concatenate([f_a[:, None], f_ab, f_b[:, None]], axis=1).ravel()


@pytest.mark.parametrize("n", [2**8, 2**11])
def test_matches_salib_on_identical_matrices(n):
    des = sobol_design(7, ISHIGAMI_LOWER, ISHIGAMI_UPPER, n)
    f_a, f_b, f_ab = des.split(ishigami(des.points()) + 3.0)  # offset: checks the centring
    problem = {"num_vars": 3, "names": ["x1", "x2", "x3"], "bounds": [[-np.pi, np.pi]] * 3}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = salib_sobol.analyze(
            problem,
            _salib_order(f_a, f_b, f_ab),
            calc_second_order=False,
            num_resamples=50,
            conf_level=0.9,
            seed=11,
        )
    res = sobol_analyze(f_a, f_b, f_ab, n_bootstrap=50, confidence=0.9, seed=11)
    np.testing.assert_allclose(res.first_order, ref["S1"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.total, ref["ST"], rtol=0, atol=1e-12)
    # same seed -> same resampling rows -> same half-widths
    np.testing.assert_allclose(res.first_order_conf, ref["S1_conf"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.total_conf, ref["ST_conf"], rtol=1e-9, atol=1e-12)


def test_ci_shrinks_like_inverse_sqrt_n():
    small = sobol_indices(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 2**10, seed=2)
    large = sobol_indices(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 2**14, seed=2)
    for a, b in (
        (small.first_order_conf, large.first_order_conf),
        (small.total_conf, large.total_conf),
    ):
        ratio = np.mean(a) / np.mean(b)  # sqrt(2^14 / 2^10) = 4
        assert 2.0 < ratio < 8.0, ratio


def test_chunking_does_not_change_results_and_seeded_bootstrap():
    calls = []

    def f(x):
        calls.append(x.shape[0])
        return ishigami(x)

    r1 = sobol_indices(f, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 256, chunk_size=100)
    assert set(calls) == {100}  # every chunk padded to one shape (compile once under jit)
    r2 = sobol_indices(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 256, chunk_size=10**6)
    np.testing.assert_array_equal(r1.first_order, r2.first_order)
    np.testing.assert_array_equal(r1.total_conf, r2.total_conf)


def test_to_dict_is_json_ready():
    res = sobol_indices(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 64, names=["a", "b", "c"])
    d = json.loads(json.dumps(res.to_dict()))
    assert d["names"] == ["a", "b", "c"]
    assert len(d["first_order_ci"]) == 3 and len(d["first_order_ci"][0]) == 2
    assert d["n_evaluations"] == 64 * 5


def test_non_power_of_two_warns():
    with pytest.warns(UserWarning, match="power of 2"):
        des = sobol_design(0, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 100)
    assert des.A.shape == (100, 3)


@pytest.mark.parametrize(
    "lower, upper, n, match",
    [
        ([0.0, 1.0], [1.0, 1.0], 16, "lower < upper"),
        ([0.0, 2.0], [1.0, 1.0], 16, "variable 1"),
        ([[0.0, 0.0]], [[1.0, 1.0]], 16, "1-D"),
        ([0.0, 0.0], [1.0, 1.0, 1.0], 16, "same shape"),
        ([0.0, 0.0], [1.0, np.inf], 16, "finite"),
        ([0.0, 0.0], [1.0, 1.0], 1, ">= 2"),
    ],
)
def test_bad_design_input(lower, upper, n, match):
    with pytest.raises(ValueError, match=match):
        sobol_indices(lambda x: x.sum(axis=1), lower, upper, n)


def test_bad_types():
    with pytest.raises(TypeError, match="integer"):
        sobol_indices(lambda x: x.sum(axis=1), [0.0], [1.0], 2.5)
    with pytest.raises(TypeError, match="seed"):
        sobol_design("zero", [0.0], [1.0], 8)
    with pytest.raises(ValueError, match="non-negative"):
        sobol_design(-1, [0.0], [1.0], 8)


def test_bad_function_output():
    lo, hi = np.zeros(2), np.ones(2)
    with pytest.raises(ValueError, match=r"shape \(m,\)"):
        sobol_indices(lambda x: x, lo, hi, 16)
    with pytest.raises(ValueError, match=r"shape \(m,\)"):
        sobol_indices(lambda x: x.sum(axis=1)[:-1], lo, hi, 16)

    def nan_f(x):
        y = x.sum(axis=1)
        return np.where(x[:, 0] > 0.5, np.nan, y)

    with pytest.raises(ValueError, match="not finite"):
        sobol_indices(nan_f, lo, hi, 16)
    with pytest.raises(ValueError, match="constant"):
        sobol_indices(lambda x: np.ones(x.shape[0]), lo, hi, 16)
    with pytest.raises(ValueError, match="chunk_size"):
        sobol_indices(lambda x: x.sum(axis=1), lo, hi, 16, chunk_size=0)


def test_bad_analyze_input():
    a, b, ab = np.arange(8.0), np.arange(8.0)[::-1].copy(), np.ones((8, 2))
    with pytest.raises(ValueError, match="f_B"):
        sobol_analyze(a, b[:-1], ab)
    with pytest.raises(ValueError, match="f_AB"):
        sobol_analyze(a, b, ab[:, 0])
    with pytest.raises(ValueError, match="confidence"):
        sobol_analyze(a, b, ab, confidence=1.5)
    with pytest.raises(ValueError, match="n_bootstrap"):
        sobol_analyze(a, b, ab, n_bootstrap=1)
    with pytest.raises(ValueError, match="names"):
        sobol_analyze(a, b, ab, names=["only_one"])
    ab[3, 1] = np.nan
    with pytest.raises(ValueError, match="f_AB is not finite"):
        sobol_analyze(a, b, ab)
