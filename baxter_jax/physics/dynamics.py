"""Inverse dynamics backends: tau(q, qd, qdd) for (..., 7) arrays.

- `mjx`: MuJoCo MJX `inverse` (`qfrc_inverse`) on the generated MJCF, the reference (docs/cost-and-constraints.md).
- `rnea`: a fused recursive Newton-Euler on the same compiled model (`rnea.py`), the fast path.
- `lagrange`: the study's own route (Eqs. 1-8, docs/model.md): D(q) from the link Jacobians, Coriolis and
  centrifugal terms and phi = dP/dq by JAX autodiff of K and P, built straight from the DH table and
  the inertial parameters of `ArmParams`, never from the MJCF. It is the independent check of `mjx`.

Both return functions of single states (7,) vectorized over any leading shape with `jnp.vectorize`.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

# mujoco.mjx prints "Failed to import warp" to stdout when the optional Warp backend is absent; keep
# stdout clean for `--json` output (the pure-JAX MJX backend used here needs no Warp).
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from baxter_jax.choices import BACKENDS
from baxter_jax.params import ArmParams
from baxter_jax.physics import rnea
from baxter_jax.physics.model import mj_model

TorqueFn = Callable[[Array, Array, Array], Array]


def _cast_floats(tree, dtype):
    """Cast every floating-point leaf (numpy or jax) of a pytree to `dtype`."""

    def cast(x):
        if isinstance(x, np.ndarray) and np.issubdtype(x.dtype, np.floating):
            return x.astype(dtype)
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def mjx_torque_fn(arm: ArmParams, dtype) -> TorqueFn:
    """MJX inverse dynamics of the arm: qfrc_inverse for (..., 7) states."""
    mx = _cast_floats(mjx.put_model(mj_model(arm)), dtype)
    d0 = _cast_floats(
        mjx.make_data(mx), dtype
    )  # make_data, not put_data: see docs/numerics.md on x64 ints

    def torque(q: Array, qd: Array, qdd: Array) -> Array:
        d = d0.replace(qpos=q, qvel=qd, qacc=qdd)
        return mjx.inverse(mx, d).qfrc_inverse.astype(
            dtype
        )  # MJX makes some zeros in float64 under x64

    return jnp.vectorize(torque, signature="(n),(n),(n)->(n)")


def _dh(a, d, alpha, theta) -> Array:
    """Homogeneous transform Rz(theta) Tz(d) Tx(a) Rx(alpha), (4, 4)."""
    ct, st, ca, sa = jnp.cos(theta), jnp.sin(theta), jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa, a * ct]),
            jnp.stack([st, ct * ca, -ct * sa, a * st]),
            jnp.stack([zero, sa, ca, d * one]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def dh_frames(arm: ArmParams, q: Array) -> Array:
    """Homogeneous transforms of DH frames 0..7 in the base frame, (8, 4, 4), for q (7,)."""
    frames = [jnp.eye(4, dtype=q.dtype)]
    for i in range(len(arm.dh_a)):
        theta = q[i] + arm.dh_theta_offset[i]
        frames.append(frames[-1] @ _dh(arm.dh_a[i], arm.dh_d[i], arm.dh_alpha[i], theta))
    return jnp.stack(frames)


def lagrange_torque_fn(arm: ArmParams, dtype) -> TorqueFn:
    """Euler-Lagrange inverse dynamics tau = D(q) qdd + C(q, qd) qd + phi(q), for (..., 7) states."""
    n = len(arm.dh_a)
    mass = jnp.asarray(arm.mass, dtype)
    com = jnp.asarray(arm.com, dtype)
    inertia = jax.vmap(jnp.diag)(jnp.asarray(arm.inertia_diag, dtype))
    damping = jnp.asarray(arm.damping, dtype)
    armature = jnp.asarray(arm.armature, dtype)
    # joint j (1-based) rotates link i >= j: angular Jacobian column j of link i is z_{j-1} or 0
    lower = jnp.asarray(np.tril(np.ones((n, n))), dtype)  # lower[i, j] = 1 if joint j moves link i

    def com_positions(q):
        frames = dh_frames(arm, q)[1:]
        return frames[:, :3, 3] + jnp.einsum("iab,ib->ia", frames[:, :3, :3], com)

    def mass_matrix(q):
        frames = dh_frames(arm, q)
        rot = frames[1:, :3, :3]
        axes = frames[:-1, :3, 2]  # z_{j-1} in the base frame, (7, 3)
        jv = jax.jacfwd(com_positions)(q)  # (7 links, 3, 7 joints)
        jw = lower[:, None, :] * axes.T[None, :, :]  # (7 links, 3, 7 joints)
        inertia_world = rot @ inertia @ jnp.swapaxes(rot, -1, -2)
        d_lin = jnp.einsum("i,iaj,iak->jk", mass, jv, jv)
        d_ang = jnp.einsum("iaj,iab,ibk->jk", jw, inertia_world, jw)
        return d_lin + d_ang

    def potential(q):
        gravity = arm.gravity * jnp.dot(mass, com_positions(q)[:, 2])
        frames = dh_frames(arm, q)
        site_a = frames[1, :3, 3] + frames[1, :3, :3] @ jnp.array([0.0, -arm.spring_a, 0.0], dtype)
        site_b = frames[2, :3, 3] + frames[2, :3, :3] @ jnp.array([0.0, 0.0, arm.spring_b], dtype)
        return gravity + 0.5 * arm.spring_stiffness * jnp.sum((site_a - site_b) ** 2)

    def torque(q: Array, qd: Array, qdd: Array) -> Array:
        momentum = lambda q_: mass_matrix(q_) @ qd
        d_momentum_dt = jax.jvp(momentum, (q,), (qd,))[1]  # dD/dt qd
        dk_dq = jax.grad(lambda q_: 0.5 * qd @ mass_matrix(q_) @ qd)(q)
        phi = jax.grad(potential)(q)
        return mass_matrix(q) @ qdd + d_momentum_dt - dk_dq + phi + damping * qd + armature * qdd

    return jnp.vectorize(torque, signature="(n),(n),(n)->(n)")


def rnea_torque_fn(arm: ArmParams, dtype, *, hide_repeated: bool = True) -> TorqueFn:
    """Fused recursive Newton-Euler on the compiled MJCF model: qfrc_inverse for (..., 7) states.

    The model's numbers are constants of the program, except where two inertial numbers are
    equal in ``dtype``: those models get them as opaque values (:func:`rnea.opaque_inertia`),
    which keeps XLA:CPU from a loop 10-14 times slower (``hide_repeated=False``: constants
    always, for benchmarks/equal_constants.py).
    """
    chain = rnea.chain_from_model(mj_model(arm))
    hide = hide_repeated and rnea.inertial_numbers_repeat(chain, dtype)

    def torque(q: Array, qd: Array, qdd: Array) -> Array:
        q, qd, qdd = jnp.broadcast_arrays(q, qd, qdd)
        columns = [[x[..., j] for j in range(x.shape[-1])] for x in (q, qd, qdd)]
        model = rnea.opaque_inertia(chain, dtype) if hide else chain
        tau = rnea.inverse_dynamics(model, *columns, jnp.cos, jnp.sin)
        shape = q.shape[:-1]
        return jnp.stack([jnp.broadcast_to(jnp.asarray(t, dtype), shape) for t in tau], axis=-1)

    return torque


def torque_fn(backend: str, arm: ArmParams, dtype) -> TorqueFn:
    """Inverse dynamics of the named backend ('mjx', 'rnea', 'lagrange'; 'rnea-pallas' is rnea's)."""
    if backend == "mjx":
        return mjx_torque_fn(arm, dtype)
    if backend in ("rnea", "rnea-pallas"):
        return rnea_torque_fn(arm, dtype)
    if backend == "lagrange":
        return lagrange_torque_fn(arm, dtype)
    raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
