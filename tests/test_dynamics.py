"""Inverse dynamics: MJX vs C MuJoCo mj_inverse, the Lagrangian route vs MJX, forward round trip."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import rel_err

from baxter_jax import ArmParams, cpu_compiler_options, mj_model, torque_fn
from baxter_jax.physics import rnea
from baxter_jax.physics.dynamics import rnea_torque_fn

N_STATES = 64


def _states(rng, n=N_STATES):
    q = rng.uniform(-np.pi, np.pi, (n, 7))
    qd = rng.uniform(-3, 3, (n, 7))
    qdd = rng.uniform(-10, 10, (n, 7))
    return q, qd, qdd


def _c_inverse(m, q, qd, qdd):
    d = mujoco.MjData(m)
    out = []
    for state in zip(q, qd, qdd):
        d.qpos[:], d.qvel[:], d.qacc[:] = state
        mujoco.mj_inverse(m, d)
        out.append(d.qfrc_inverse.copy())
    return np.array(out)


@pytest.fixture(scope="module")
def torques64():
    """jit-compiled float64 torque functions of both backends, for the default arm."""
    arm = ArmParams()
    return {
        b: jax.jit(torque_fn(b, arm, jnp.float64), compiler_options=cpu_compiler_options(b))
        for b in ("mjx", "rnea", "lagrange")
    }


@pytest.mark.parametrize("backend", ["mjx", "rnea"])
def test_matches_c_mujoco(rng, torques64, backend):
    q, qd, qdd = _states(rng)
    ref = _c_inverse(mj_model(), q, qd, qdd)
    tau = np.asarray(torques64[backend](q, qd, qdd))
    errs = [rel_err(tau[i], ref[i]) for i in range(N_STATES)]
    assert max(errs) <= 1e-10, max(errs)


def test_rnea_matches_mjx(rng, torques64):
    q, qd, qdd = _states(rng)
    tau_mjx = np.asarray(torques64["mjx"](q, qd, qdd))
    tau = np.asarray(torques64["rnea"](q, qd, qdd))
    assert max(rel_err(tau[i], tau_mjx[i]) for i in range(N_STATES)) <= 1e-12


def test_lagrange_matches_mjx(rng, torques64):
    q, qd, qdd = _states(rng)
    tau_mjx = np.asarray(torques64["mjx"](q, qd, qdd))
    tau_lag = np.asarray(torques64["lagrange"](q, qd, qdd))
    errs = [rel_err(tau_lag[i], tau_mjx[i]) for i in range(N_STATES)]
    assert max(errs) <= 1e-9, max(errs)


def test_any_leading_shape(rng, torques64):
    q, qd, qdd = (x.reshape(4, 16, 7) for x in _states(rng))
    flat = np.asarray(torques64["mjx"](*(x.reshape(-1, 7) for x in (q, qd, qdd))))
    np.testing.assert_array_equal(np.asarray(torques64["mjx"](q, qd, qdd)).reshape(-1, 7), flat)


def test_inverse_forward_round_trip(rng, torques64):
    """C MuJoCo forward dynamics with tau applied returns the qdd that produced tau."""
    m = mj_model()
    d = mujoco.MjData(m)
    q, qd, qdd = _states(rng)
    tau = np.asarray(torques64["mjx"](q, qd, qdd))
    for i in range(N_STATES):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q[i], qd[i], tau[i]
        mujoco.mj_forward(m, d)
        assert rel_err(d.qacc, qdd[i]) <= 1e-9


@pytest.mark.parametrize("backend", ["rnea", "lagrange"])
def test_backends_agree_with_damping_armature_and_another_spring(rng, backend):
    """Options beyond the defaults reach every backend as they reach C MuJoCo."""
    arm = ArmParams(spring_stiffness=3000.0, damping=(0.5,) * 7, armature=(0.01,) * 7)
    q, qd, qdd = _states(rng, 8)
    ref = _c_inverse(mj_model(arm), q, qd, qdd)
    tau = np.asarray(jax.jit(torque_fn(backend, arm, jnp.float64))(q, qd, qdd))
    assert max(rel_err(tau[i], ref[i]) for i in range(8)) <= 1e-10


def _link7_com_at(x: float, y: float) -> ArmParams:
    com = np.asarray(ArmParams().com)
    com[6, :2] = x, y
    return ArmParams().replace(com=tuple(map(tuple, com)))


def test_repeated_inertial_numbers_are_found_in_the_dtype():
    def repeat(arm, dtype):
        return rnea.inertial_numbers_repeat(rnea.chain_from_model(mj_model(arm)), dtype)

    assert not repeat(ArmParams(), np.float32)
    assert repeat(_link7_com_at(-0.05, -0.05), np.float64)
    close = _link7_com_at(-0.05, -0.05 * (1 + 1e-9))  # equal once rounded to float32
    assert repeat(close, np.float32)
    assert not repeat(close, np.float64)


def test_repeated_inertial_numbers_reach_xla_opaque_with_the_same_torques(rng):
    """A model with two equal inertial numbers (the identified fits' box corners): its numbers
    go behind an optimization barrier, and the torques stay C MuJoCo's and the constants'."""
    arm = _link7_com_at(-0.05, -0.05)
    q, qd, qdd = _states(rng, 16)
    hidden = jax.jit(torque_fn("rnea", arm, jnp.float64))
    folded = jax.jit(rnea_torque_fn(arm, jnp.float64, hide_repeated=False))
    assert "optimization_barrier" in hidden.lower(q, qd, qdd).as_text()
    assert "optimization_barrier" not in folded.lower(q, qd, qdd).as_text()
    study = jax.jit(torque_fn("rnea", ArmParams(), jnp.float64))
    assert "optimization_barrier" not in study.lower(q, qd, qdd).as_text()
    ref = _c_inverse(mj_model(arm), q, qd, qdd)
    tau, tau_folded = np.asarray(hidden(q, qd, qdd)), np.asarray(folded(q, qd, qdd))
    assert max(rel_err(tau[i], ref[i]) for i in range(16)) <= 1e-10
    assert max(rel_err(tau[i], tau_folded[i]) for i in range(16)) <= 1e-13


def test_unknown_backend():
    with pytest.raises(ValueError, match="unknown backend 'pinocchio'"):
        torque_fn("pinocchio", ArmParams(), jnp.float64)
