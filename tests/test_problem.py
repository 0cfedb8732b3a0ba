"""The energy problem: box, scaling, chunked fun / value_and_grad vs the evaluator, strict penalties."""

from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

from baxter_jax import Evaluator, Task, cpu_compiler_options, params
from baxter_jax.optim.base import evaluate_scaled
from baxter_jax.physics.dynamics import BACKENDS
from baxter_jax.problem import (
    PENALTY_WEIGHT_J,
    Formulation,
    constraint_violations,
    join,
    make_problem,
    penalty,
    split,
)

TASK = Task(n_samples=121)  # exactness is claimed path against path on the same grid
FAST = "rnea" if "rnea" in BACKENDS else "mjx"  # for checks that do not depend on the backend
NOMINAL = np.concatenate(params.COEFFICIENT_SETS["nominal"])
CORNER = np.concatenate(
    [params.B_MIN, params.C_MIN]
)  # ends short at t_f (docs/cost-and-constraints.md)


@pytest.fixture(scope="module")
def mjx_ev():
    return Evaluator(TASK, backend="mjx", dtype="float64")


@pytest.fixture(scope="module")
def fast_ev():
    return Evaluator(TASK, backend=FAST, dtype="float64")


@pytest.fixture(scope="module")
def points(rng):
    """Nominal, the corner, Table 5's GA optimum and five uniform draws from the paper box, (8, 14)."""
    lower, upper = Formulation("paper").bounds()
    draws = rng.uniform(lower, upper, (5, 14))
    return np.vstack([NOMINAL, CORNER, np.concatenate(params.COEFFICIENT_SETS["paper-ga"]), draws])


def _evaluate(ev, x):
    """Host-side Evaluator.evaluate (an independent compiled path) of points x (n, 14)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Table 5's GA point lies outside the paper box
        return ev.evaluate(x[:, :7], x[:, 7:])


def test_formulations_boxes_scale_and_validation():
    lo, hi = Formulation("paper").bounds()
    np.testing.assert_array_equal(lo, np.concatenate([params.B_MIN, params.C_MIN]))
    np.testing.assert_array_equal(hi, np.concatenate([params.B_MAX, params.C_MAX]))
    np.testing.assert_array_equal(Formulation("strict").bounds()[0], lo)
    lo5, hi5 = Formulation("paper-t5").bounds()
    np.testing.assert_array_equal(lo5, [0.009] * 7 + [2.4] * 7)
    np.testing.assert_array_equal(hi5, [0.025] * 7 + [4.1] * 7)
    assert Formulation("strict").penalized and not Formulation("paper-t5").penalized
    with pytest.raises(ValueError, match=r"unknown preset 'tight'; expected one of"):
        Formulation("tight")
    with pytest.raises(ValueError, match="penalty_weight_J must be a positive finite"):
        Formulation("strict", penalty_weight_J=-1.0)
    with pytest.raises(ValueError, match="chunk_size must be a positive integer"):
        make_problem("paper", Evaluator(TASK, backend=FAST), chunk_size=0)
    x = jnp.asarray(np.vstack([NOMINAL, CORNER]))
    B, C = split(x)
    assert B.shape == C.shape == (2, 7)
    np.testing.assert_array_equal(join(B, C), x)


def test_problem_box_scale_and_mjx_compiler_options(mjx_ev):
    problem = make_problem("strict", mjx_ev)
    np.testing.assert_array_equal(problem.scale, [1e4] * 7 + [1e2] * 7)  # Eqs. 17-18
    assert problem.names[0] == "B_s0" and problem.names[-1] == "C_w2"
    assert problem.compiler_options == cpu_compiler_options("mjx")
    if jax.default_backend() == "cpu":
        assert problem.compiler_options == {"xla_disable_hlo_passes": "fusion"}


@pytest.fixture(scope="module")
def strict_mjx(mjx_ev):
    # chunk_size 3: 8 points run as lax.map over 3 chunks, the last padded
    return make_problem("strict", mjx_ev, chunk_size=3)


def test_fun_equals_evaluator_energy_plus_penalty(mjx_ev, strict_mjx, points):
    z = strict_mjx.to_scaled(jnp.asarray(points))
    f = np.asarray(evaluate_scaled(z, strict_mjx))  # the optimizers' jitted path
    t0 = time.perf_counter()
    np.asarray(evaluate_scaled(z, strict_mjx))
    elapsed = time.perf_counter() - t0
    report = _evaluate(mjx_ev, points)
    ref = report.energy_J + np.asarray(penalty(report))
    np.testing.assert_allclose(f, ref, rtol=1e-12, atol=1e-12)
    assert f[0] == pytest.approx(report.energy_J[0], rel=1e-12)  # nominal: feasible, no penalty
    assert f[1] > report.energy_J[1] + 1.0  # the corner pays for ending short
    # with XLA:CPU's fusion pass on, MJX takes ~1 s per 121-sample trajectory; off, ~5 ms
    assert elapsed < 3.0, f"8 MJX trajectories took {elapsed:.1f} s: compiler options not applied?"


def test_strict_penalty_zero_when_feasible_positive_at_the_corner(mjx_ev):
    report = _evaluate(mjx_ev, np.vstack([NOMINAL, CORNER]))
    v = {k: np.asarray(a) for k, a in constraint_violations(report).items()}
    assert bool(report.arrival_ok[0]) and not bool(report.arrival_ok[1])
    assert v["torque"][0] == v["velocity"][0] == v["arrival"][0] == 0.0
    assert np.asarray(penalty(report))[0] == 0.0
    # docs/cost-and-constraints.md: at (B_min, C_min) S1 ends 1.6 deg short, W0 2.6, W2 0.9, S0 0.6
    np.testing.assert_allclose(
        report.arrival_error_deg[1][[1, 4, 6, 0]], [1.6, 2.6, 0.9, 0.6], atol=0.06
    )
    expected_v = np.sum(np.maximum(report.arrival_error_deg[1] / 0.5 - 1.0, 0.0))
    assert v["arrival"][1] == pytest.approx(expected_v, rel=1e-12) and expected_v > 5
    assert v["torque"][1] == 0.0 and v["velocity"][1] == 0.0
    p = np.asarray(penalty(report))[1]
    assert p == pytest.approx(PENALTY_WEIGHT_J * (expected_v + expected_v**2), rel=1e-12)
    assert np.asarray(penalty(report, 3.0))[1] == pytest.approx(3.0 * p / PENALTY_WEIGHT_J)


def test_torque_and_velocity_violations_are_normalized_excess():
    from baxter_jax.energy import EnergyReport

    peak_tau = np.array([[60.0, 10, 10, 10, 15, 1, 1]])  # S0 20 % over, W0 exactly at its limit
    peak_qd = np.array([[1.5, 1.5, 3.0, 0, 0, 0, 8.0]])  # E0 100 % over, W2 100 % over
    z = np.zeros((1, 7))
    report = EnergyReport(
        np.ones(1), z, peak_tau, peak_qd, z, np.array([False]), np.array([False]), np.array([True])
    )
    v = constraint_violations(report)
    assert float(v["torque"][0]) == pytest.approx(0.2)
    assert float(v["velocity"][0]) == pytest.approx(2.0)
    assert float(v["arrival"][0]) == 0.0
    assert float(penalty(report, 10.0)[0]) == pytest.approx(10.0 * (0.2 + 0.04 + 2.0 + 4.0))


def test_paper_presets_are_the_plain_energy(fast_ev, points):
    for preset in ("paper", "paper-t5"):
        problem = make_problem(preset, fast_ev, chunk_size=4)
        f = np.asarray(evaluate_scaled(problem.to_scaled(jnp.asarray(points)), problem))
        ref = _evaluate(fast_ev, points).energy_J
        np.testing.assert_allclose(f, ref, rtol=1e-12)


def test_value_and_grad_equals_energy_and_grad_and_central_differences(fast_ev, rng):
    # feasible interior points (strict penalty and its gradient are zero there)
    lower, upper = Formulation("strict").bounds()
    x = np.vstack([NOMINAL, 0.5 * (lower + upper), 0.3 * lower + 0.7 * upper])
    problem = make_problem("strict", fast_ev, grad_chunk_size=2)  # 3 points: 2 chunks, padded
    value_and_grad = jax.jit(problem.value_and_grad)
    f, g = (np.asarray(a) for a in value_and_grad(jnp.asarray(x)))
    e, gb, gc = fast_ev.energy_and_grad(x[:, :7], x[:, 7:])
    np.testing.assert_allclose(f, e, rtol=1e-12)
    exact = np.concatenate([gb, gc], axis=1)
    assert (
        max(rel_err(g[i], exact[i]) for i in range(3)) < 1e-10
    )  # docs/cost-and-constraints.md#tolerances, per point
    # central differences of the host-side energies, step 1e-4 in the scaled variables
    h = 1e-4 / problem.scale
    plus = x[:, None, :] + np.eye(14) * h
    minus = x[:, None, :] - np.eye(14) * h
    both = np.concatenate([plus, minus]).reshape(-1, 14)
    energies = _evaluate(fast_ev, both).energy_J.reshape(2, 3, 14)
    fd = (energies[0] - energies[1]) / (2 * h)
    assert max(rel_err(g[i], fd[i]) for i in range(3)) < 1e-5
    # gradients in scaled variables are what the optimizers see
    _, gz = problem.value_and_grad_scaled(problem.to_scaled(jnp.asarray(x)))
    assert rel_err(np.asarray(gz), g / problem.scale) < 1e-10


def test_staged_functions_are_each_stage_of_the_strict_problem(fast_ev, points):
    # Both stages of a two-stage run in one traced function: where `relaxed` the relaxation's
    # (the energy, 'paper'), else the strict objective. Values against the host-side report
    # (energy, energy + penalty), gradients against each stage's own value_and_grad (float64;
    # XLA may fuse the programs differently, hence to rounding). The problem and the 3 points
    # are those of the value_and_grad test above, so its strict program is compiled once.
    problem = make_problem("strict", fast_ev, grad_chunk_size=2)
    assert problem.relaxation.staged is None and make_problem("paper", fast_ev).staged is None
    fun, value_and_grad = (jax.jit(f) for f in problem.staged)
    report = _evaluate(fast_ev, points)
    lower, upper = Formulation("strict").bounds()
    x = jnp.asarray(np.vstack([NOMINAL, CORNER, 0.3 * lower + 0.7 * upper]))
    for relaxed, target in ((True, problem.relaxation), (False, problem)):
        flag = jnp.bool_(relaxed)
        ref = report.energy_J + (0.0 if relaxed else np.asarray(penalty(report)))
        np.testing.assert_allclose(np.asarray(fun(jnp.asarray(points), flag)), ref, rtol=1e-12)
        v, g = (np.asarray(a) for a in value_and_grad(x, flag))
        ref_v, ref_g = (np.asarray(a) for a in jax.jit(target.value_and_grad)(x))
        np.testing.assert_allclose(v, ref_v, rtol=1e-12)
        assert max(rel_err(g[i], ref_g[i]) for i in range(len(g))) < 1e-10
        assert (v[1] > report.energy_J[1] + 1.0) is not relaxed  # the corner pays when strict
    # the stage is a traced input: one compiled program serves both
    assert fun._cache_size() == value_and_grad._cache_size() == 1
