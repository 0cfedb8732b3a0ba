"""S-curves: endpoints, analytic derivatives vs autodiff in t, finite parameter gradients at t = 0."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from baxter_jax import arrival_error_deg, joint_states, params

START = jnp.asarray(params.START_DEG)
END = jnp.asarray(params.END_DEG)
NOMINAL = (jnp.asarray(params.NOMINAL_B), jnp.asarray(params.NOMINAL_C))


def test_endpoints_and_rest_at_start():
    t = jnp.linspace(0.0, 12.0, 1201)
    q, qd, qdd = joint_states(*NOMINAL, t, START, END)
    np.testing.assert_allclose(q[0], np.radians(params.START_DEG), atol=1e-15)
    np.testing.assert_allclose(q[-1], np.radians(params.END_DEG), atol=1e-6)
    np.testing.assert_array_equal(qd[0], 0.0)
    np.testing.assert_array_equal(qdd[0], 0.0)


def test_analytic_derivatives_match_autodiff_in_time():
    def q_of_t(t):
        return joint_states(*NOMINAL, jnp.atleast_1d(t), START, END)[0][0]

    for t in (0.3, 2.0, 5.5, 9.0, 12.0):
        _, qd, qdd = joint_states(*NOMINAL, jnp.array([t]), START, END)
        np.testing.assert_allclose(qd[0], jax.jacfwd(q_of_t)(t), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(
            qdd[0], jax.jacfwd(jax.jacfwd(q_of_t))(t), rtol=1e-11, atol=1e-13
        )


@pytest.mark.parametrize("C_value", [2.0, 2.19, 3.0, 4.3])
def test_parameter_gradients_finite_everywhere_including_t0(C_value):
    t = jnp.linspace(0.0, 12.0, 49)
    B = jnp.full(7, 0.01)
    C = jnp.full(7, C_value)

    def total(B, C):
        q, qd, qdd = joint_states(B, C, t, START, END)
        return jnp.sum(q) + jnp.sum(qd) + jnp.sum(qdd)

    gB, gC = jax.grad(total, argnums=(0, 1))(B, C)
    assert np.all(np.isfinite(gB)) and np.all(np.isfinite(gC))
    # per-sample jacobians too, the t = 0 row included
    jac = jax.jacrev(lambda C: joint_states(B, C, t, START, END)[2])(C)
    assert np.all(np.isfinite(jac))


def test_any_leading_batch_shape():
    B = jnp.broadcast_to(NOMINAL[0], (2, 3, 7))
    C = jnp.broadcast_to(NOMINAL[1], (2, 3, 7))
    t = jnp.linspace(0.0, 12.0, 11)
    q, qd, qdd = joint_states(B, C, t, START, END)
    assert q.shape == qd.shape == qdd.shape == (2, 3, 11, 7)
    single = joint_states(*NOMINAL, t, START, END)[0]
    np.testing.assert_array_equal(q[1, 2], single)


def test_box_corner_ends_short_as_spec_states():
    """docs/cost-and-constraints.md: B, C at their lower bounds end short at 12 s: S1 1.6, W0 2.6, W2 0.9, S0 0.6 deg."""
    err = np.asarray(
        arrival_error_deg(jnp.asarray(params.B_MIN), jnp.asarray(params.C_MIN), 12.0, START, END)
    )
    for joint, expected in (("s1", 1.6), ("w0", 2.6), ("w2", 0.9), ("s0", 0.6)):
        assert err[params.JOINT_NAMES.index(joint)] == pytest.approx(expected, abs=0.05)
    q_end = joint_states(
        jnp.asarray(params.B_MIN), jnp.asarray(params.C_MIN), jnp.array([12.0]), START, END
    )[0]
    np.testing.assert_allclose(
        np.abs(np.degrees(q_end[0]) - np.asarray(params.END_DEG)), err, atol=1e-9
    )
