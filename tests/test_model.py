"""The MJCF model: generator vs asset, structure, kinematics vs the DH table, the spring."""

import pathlib

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from baxter_jax import ASSET_PATH, ArmParams, dh_frames, mj_model, mjcf_xml, params
from baxter_jax.physics.model import END_EFFECTOR_SITE


def test_generator_reproduces_checked_in_asset():
    assert pathlib.Path(ASSET_PATH).read_text() == mjcf_xml(), "run: baxter-jax model --write"


def test_compiled_structure():
    m = mj_model()
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
    assert names == list(params.JOINT_NAMES)
    assert m.nq == m.nv == 7 and m.nu == 0
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    assert not m.opt.disableflags & (
        mujoco.mjtDisableBit.mjDSBL_SPRING | mujoco.mjtDisableBit.mjDSBL_DAMPER
    )
    np.testing.assert_allclose(m.body_mass[1:], params.LINK_MASS_KG)
    np.testing.assert_allclose(m.body_ipos[1:], params.LINK_COM_M, atol=1e-15)
    np.testing.assert_allclose(m.body_inertia[1:], params.LINK_INERTIA_DIAG_KG_M2)
    np.testing.assert_allclose(m.body_iquat[1:], np.tile([1.0, 0, 0, 0], (7, 1)), atol=1e-15)
    assert np.all(m.dof_damping == 0) and np.all(m.dof_armature == 0)
    assert m.ntendon == 1
    assert m.tendon_stiffness[0] == params.SPRING_STIFFNESS_N_M
    np.testing.assert_array_equal(m.tendon_lengthspring[0], [0.0, 0.0])
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)


def test_visual_geoms_are_massless():
    m = mj_model()
    # explicit inertials: the capsules add no mass or inertia
    np.testing.assert_allclose(m.body_subtreemass[1], sum(params.LINK_MASS_KG))


def test_end_effector_site_equals_dh_product(rng):
    m = mj_model()
    d = mujoco.MjData(m)
    arm = ArmParams()
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, END_EFFECTOR_SITE)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 7)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        frames = np.asarray(dh_frames(arm, q))
        np.testing.assert_allclose(d.site_xpos[site], frames[7, :3, 3], atol=1e-14)
        np.testing.assert_allclose(d.site_xmat[site].reshape(3, 3), frames[7, :3, :3], atol=1e-14)
        for i in range(1, 8):  # every body frame is its DH frame
            np.testing.assert_allclose(d.xpos[i], frames[i, :3, 3], atol=1e-14)
            np.testing.assert_allclose(d.xmat[i].reshape(3, 3), frames[i, :3, :3], atol=1e-14)


@jax.jit
def _mjx_forward(mx, q, qd):
    return mjx.forward(mx, mjx.make_data(mx).replace(qpos=q, qvel=qd))


@pytest.mark.parametrize("k", [params.SPRING_STIFFNESS_N_M, 5000.0])
def test_spring_passive_force(rng, k):
    arm = ArmParams(spring_stiffness=k)
    m = mj_model(arm)
    d = mujoco.MjData(m)
    mx = mjx.put_model(m)
    for _ in range(10):
        q = rng.uniform(-1.5, 1.5, 7)
        d.qpos[:] = q
        d.qvel[:] = rng.uniform(-1, 1, 7)  # no damping: velocity must not matter
        mujoco.mj_forward(m, d)
        expected = np.zeros(7)
        expected[1] = -k * arm.spring_a * arm.spring_b * np.cos(q[1])
        np.testing.assert_allclose(d.qfrc_passive, expected, rtol=1e-12, atol=1e-12)
        dx = _mjx_forward(mx, q, d.qvel.copy())
        np.testing.assert_allclose(np.asarray(dx.qfrc_passive), expected, rtol=1e-12, atol=1e-12)
