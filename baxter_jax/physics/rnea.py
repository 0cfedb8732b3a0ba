"""A fused recursive Newton-Euler inverse dynamics for the arm's serial chain of hinges.

Every kinematic and inertial number is read from the compiled MuJoCo model (the MJCF asset stays the
single source of truth) and folded into the computation as a constant (a model with two equal
inertial numbers gets those as opaque values, :func:`opaque_inertia`). The recursion is written in
scalar arithmetic on arrays of any shape (a vector is a tuple of 3 arrays, a rotation a 3x3 tuple),
with exact zeros and ones of the constants skipped, so XLA sees one long elementwise graph that it
fuses into a few kernels: no (candidates x time x links) intermediate has to reach device memory,
and no tiny matrix product is sent to a matmul unit.

Frames follow MuJoCo: body i sits at (pos, quat) in its parent and turns about `jnt_axis` through
`jnt_pos` (body coordinates). The S1 spring, a spatial tendon between two sites, enters as the pair
of forces it exerts on its two bodies; joint damping and armature as MuJoCo defines them. The result
equals `mjx.inverse(...).qfrc_inverse` (tested to 1e-12 in float64).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import Array

Scalar = float | Array
Vec = tuple[Scalar, Scalar, Scalar]
Mat = tuple[Vec, Vec, Vec]


def _const(x) -> bool:
    return isinstance(x, (int, float))


def _add(*xs: Scalar) -> Scalar:
    out: Scalar = 0.0
    for x in xs:
        if _const(x) and x == 0:
            continue
        out = x if (_const(out) and out == 0) else out + x
    return out


def _mul(a: Scalar, b: Scalar) -> Scalar:
    if (_const(a) and a == 0) or (_const(b) and b == 0):
        return 0.0
    if _const(a) and a == 1:
        return b
    if _const(b) and b == 1:
        return a
    if _const(a) and a == -1:
        return -b
    if _const(b) and b == -1:
        return -a
    return a * b


def scale(x: Scalar, s: Scalar) -> Scalar:
    """x * s, with an exact constant 0 of x kept as the constant 0 (so the graph skips it)."""
    return _mul(x, s)


def _neg(v: Vec) -> Vec:
    return tuple(_mul(-1.0, x) for x in v)


def _vadd(*vs: Vec) -> Vec:
    return tuple(_add(*(v[i] for v in vs)) for i in range(3))


def _vscale(s: Scalar, v: Vec) -> Vec:
    return tuple(_mul(s, x) for x in v)


def _cross(u: Vec, v: Vec) -> Vec:
    return (
        _add(_mul(u[1], v[2]), _mul(-1.0, _mul(u[2], v[1]))),
        _add(_mul(u[2], v[0]), _mul(-1.0, _mul(u[0], v[2]))),
        _add(_mul(u[0], v[1]), _mul(-1.0, _mul(u[1], v[0]))),
    )


def _dot(u: Vec, v: Vec) -> Scalar:
    return _add(*(_mul(a, b) for a, b in zip(u, v)))


def _mv(R: Mat, v: Vec) -> Vec:
    return tuple(_dot(R[i], v) for i in range(3))


def _mtv(R: Mat, v: Vec) -> Vec:
    return tuple(_add(*(_mul(R[j][i], v[j]) for j in range(3))) for i in range(3))


def _mm(A: Mat, B: Mat) -> Mat:
    return tuple(
        tuple(_add(*(_mul(A[i][k], B[k][j]) for k in range(3))) for j in range(3)) for i in range(3)
    )


def _clean(x, tol: float = 1e-14) -> tuple:
    """Model constants as Python floats; rounding noise such as cos(pi/2) = 6e-17 becomes an exact 0."""
    arr = np.asarray(x, dtype=np.float64)
    arr = np.where(np.abs(arr) < tol, 0.0, arr)
    arr = np.where(np.abs(np.abs(arr) - 1.0) < tol, np.sign(arr), arr)
    return (
        tuple(map(float, arr.reshape(-1)))
        if arr.ndim == 1
        else tuple(tuple(map(float, r)) for r in arr)
    )


def _quat_to_mat(quat) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=np.float64))
    return out.reshape(3, 3)


@dataclasses.dataclass(frozen=True)
class Link:
    """One body of the chain, in its own frame (constants, Python floats)."""

    pos: Vec  # body origin in the parent frame at q = 0
    rot: Mat  # body orientation in the parent frame at q = 0
    axis: Vec  # unit hinge axis
    anchor: Vec  # a point on the hinge axis
    anchor_in_parent: Vec  # the same point in the parent frame (fixed in both bodies)
    mass: float
    com: Vec
    inertia: Mat  # about the COM
    damping: float
    armature: float


@dataclasses.dataclass(frozen=True)
class Spring:
    """A two-site spatial tendon with a linear spring of rest length `length` (no deadband)."""

    body_a: int  # chain indices (0 = first link)
    site_a: Vec
    body_b: int
    site_b: Vec
    stiffness: float
    length: float


@dataclasses.dataclass(frozen=True)
class Chain:
    links: tuple[Link, ...]
    gravity: Vec
    springs: tuple[Spring, ...]


def chain_from_model(m: mujoco.MjModel) -> Chain:
    """Read the serial chain of hinges (and its two-site spring tendons) from a compiled model."""
    if not (m.nbody - 1 == m.njnt == m.nv == m.nq):
        raise ValueError("rnea needs one hinge joint per body")
    links = []
    for i in range(1, m.nbody):
        j = int(m.body_jntadr[i])
        if (
            m.body_parentid[i] != i - 1
            or m.body_jntnum[i] != 1
            or m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE
        ):
            raise ValueError(f"rnea needs a serial chain of single hinges; body {i} is not one")
        if m.qpos0[j] != 0:
            raise ValueError("rnea assumes a joint reference of 0")
        rot = _quat_to_mat(m.body_quat[i])
        anchor = m.jnt_pos[j]
        inertia_rot = _quat_to_mat(m.body_iquat[i])
        inertia = inertia_rot @ np.diag(m.body_inertia[i]) @ inertia_rot.T
        links.append(
            Link(
                pos=_clean(m.body_pos[i]),
                rot=_clean(rot),
                axis=_clean(m.jnt_axis[j]),
                anchor=_clean(anchor),
                anchor_in_parent=_clean(m.body_pos[i] + rot @ anchor),
                mass=float(m.body_mass[i]),
                com=_clean(m.body_ipos[i]),
                inertia=_clean(inertia),
                damping=float(m.dof_damping[j]),
                armature=float(m.dof_armature[j]),
            )
        )
    springs = []
    for t in range(m.ntendon):
        adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
        sites = [int(m.wrap_objid[adr + k]) for k in range(num)]
        if num != 2 or any(m.wrap_type[adr + k] != mujoco.mjtWrap.mjWRAP_SITE for k in range(2)):
            raise ValueError("rnea supports spatial tendons between exactly two sites")
        lo, hi = m.tendon_lengthspring[t]
        if lo != hi or m.tendon_damping[t] != 0:
            raise ValueError("rnea supports tendon springs without deadband or damping")
        (sa, sb) = sites
        ba, bb = int(m.site_bodyid[sa]) - 1, int(m.site_bodyid[sb]) - 1
        if ba > bb:
            (sa, ba), (sb, bb) = (sb, bb), (sa, ba)
        springs.append(
            Spring(
                ba,
                _clean(m.site_pos[sa]),
                bb,
                _clean(m.site_pos[sb]),
                float(m.tendon_stiffness[t]),
                float(lo),
            )
        )
    return Chain(links=tuple(links), gravity=_clean(m.opt.gravity), springs=tuple(springs))


def _inertial_slots(chain: Chain):
    """The chain's nonzero inertial numbers, and per link and spring where each one goes.

    A slot is an index into the numbers, or None where the number is an exact zero;
    an inertia's lower triangle shares the upper triangle's slots (the matrix is symmetric).
    """
    numbers: list[float] = []

    def take(x: float) -> int | None:
        if x == 0:
            return None
        numbers.append(float(x))
        return len(numbers) - 1

    def symmetric(m: Mat):
        upper = {(i, j): take(m[i][j]) for i in range(3) for j in range(i, 3)}
        return tuple(tuple(upper[min(i, j), max(i, j)] for j in range(3)) for i in range(3))

    links = [
        (
            take(link.mass),
            tuple(take(x) for x in link.com),
            symmetric(link.inertia),
            take(link.damping),
            take(link.armature),
        )
        for link in chain.links
    ]
    springs = [take(sp.stiffness) for sp in chain.springs]
    return numbers, links, springs


def inertial_numbers_repeat(chain: Chain, dtype) -> bool:
    """Whether two of the chain's nonzero inertial numbers are equal in ``dtype``."""
    numbers = np.asarray(_inertial_slots(chain)[0], dtype)
    return np.unique(numbers).size < numbers.size


def opaque_inertia(chain: Chain, dtype) -> Chain:
    """The chain with its nonzero inertial numbers as one ``dtype`` array behind an optimization barrier.

    Call it inside the traced function. The masses, centres of mass, inertias, damping, armature
    and spring stiffness then reach XLA as values it cannot see, not as constants it folds: the
    same numbers, with the products of two of them rounded in another order (torques equal to
    rounding). XLA:CPU emits a loop 10-14 times slower for a model where two of these constants
    are equal and its common-subexpression pass merges their products (docs/numerics.md, "Equal
    constants"); :func:`inertial_numbers_repeat` says when. Exact zeros stay the constant 0, so
    the graph still skips them; the kinematic numbers stay constants.
    """
    numbers, link_slots, spring_slots = _inertial_slots(chain)
    if not numbers:
        return chain
    values = jax.lax.optimization_barrier(jnp.asarray(numbers, dtype))

    def get(k: int | None) -> Scalar:
        return 0.0 if k is None else values[k]

    links = tuple(
        dataclasses.replace(
            link,
            mass=get(mass),
            com=tuple(get(k) for k in com),
            inertia=tuple(tuple(get(k) for k in row) for row in inertia),
            damping=get(damping),
            armature=get(armature),
        )
        for link, (mass, com, inertia, damping, armature) in zip(chain.links, link_slots)
    )
    springs = tuple(
        dataclasses.replace(sp, stiffness=get(k)) for sp, k in zip(chain.springs, spring_slots)
    )
    return dataclasses.replace(chain, links=links, springs=springs)


def _axis_rotation(axis: Vec, c: Array, s: Array) -> Mat:
    """Rotation by the angle with cosine c and sine s about a constant unit axis (Rodrigues)."""
    x, y, z = axis
    v = _add(1.0, _mul(-1.0, c))  # 1 - cos
    return (
        (
            _add(c, _mul(x * x, v)),
            _add(_mul(x * y, v), _mul(-z, s)),
            _add(_mul(x * z, v), _mul(y, s)),
        ),
        (
            _add(_mul(x * y, v), _mul(z, s)),
            _add(c, _mul(y * y, v)),
            _add(_mul(y * z, v), _mul(-x, s)),
        ),
        (
            _add(_mul(x * z, v), _mul(-y, s)),
            _add(_mul(y * z, v), _mul(x, s)),
            _add(c, _mul(z * z, v)),
        ),
    )


def inverse_dynamics(
    chain: Chain, q: Sequence[Array], qd: Sequence[Array], qdd: Sequence[Array], cos, sin
) -> list[Scalar]:
    """Joint torques (qfrc_inverse) from per-joint arrays of any common shape; one list entry a joint.

    `cos` and `sin` are the array functions to use (jnp.cos, jnp.sin).
    """
    n = len(chain.links)
    rel_rot, rel_pos = [], []  # body i in its parent at the current q
    omega, alpha, acc = [], [], []  # body angular velocity/acceleration and origin acceleration
    w_prev: Vec = (0.0, 0.0, 0.0)
    dw_prev: Vec = (0.0, 0.0, 0.0)
    a_prev: Vec = _neg(chain.gravity)  # gravity as an upward acceleration of the base
    for i, link in enumerate(chain.links):
        R = _mm(link.rot, _axis_rotation(link.axis, cos(q[i]), sin(q[i])))
        rel_rot.append(R)
        rel_pos.append(_vadd(link.anchor_in_parent, _neg(_mv(R, link.anchor))))
        spin = _vscale(qd[i], link.axis)
        w = _vadd(_mtv(R, w_prev), spin)
        dw = _vadd(_mtv(R, dw_prev), _vscale(qdd[i], link.axis), _cross(w, spin))
        c = link.anchor_in_parent  # the hinge point, fixed in parent and child
        a_anchor = _mtv(R, _vadd(a_prev, _cross(dw_prev, c), _cross(w_prev, _cross(w_prev, c))))
        r = _neg(link.anchor)  # body origin relative to the hinge point
        a = _vadd(a_anchor, _cross(dw, r), _cross(w, _cross(w, r)))
        omega.append(w)
        alpha.append(dw)
        acc.append(a)
        w_prev, dw_prev, a_prev = w, dw, a

    # external forces (body frame) and their points of application from the tendon springs
    external: list[list[tuple[Vec, Vec]]] = [[] for _ in range(n)]
    for sp in chain.springs:
        x = sp.site_b  # site b expressed in body a's frame
        for k in range(sp.body_b, sp.body_a, -1):
            x = _vadd(rel_pos[k], _mv(rel_rot[k], x))
        d = _vadd(x, _neg(sp.site_a))  # from site a to site b, in body a's frame
        if sp.length == 0:
            gain: Scalar = sp.stiffness
        else:
            length = (_dot(d, d)) ** 0.5
            gain = _mul(sp.stiffness, _add(1.0, _mul(-sp.length, 1.0 / length)))
        f_a = _vscale(gain, d)  # the spring pulls a toward b
        f_b = _neg(f_a)
        for k in range(sp.body_a + 1, sp.body_b + 1):
            f_b = _mtv(rel_rot[k], f_b)
        external[sp.body_a].append((f_a, sp.site_a))
        external[sp.body_b].append((f_b, sp.site_b))

    tau: list[Scalar] = [0.0] * n
    f_next: Vec = (0.0, 0.0, 0.0)
    n_next: Vec = (0.0, 0.0, 0.0)
    for i in range(n - 1, -1, -1):
        link, w, dw = chain.links[i], omega[i], alpha[i]
        a_com = _vadd(acc[i], _cross(dw, link.com), _cross(w, _cross(w, link.com)))
        force = _vscale(link.mass, a_com)
        moment = _vadd(
            _mv(link.inertia, dw), _cross(w, _mv(link.inertia, w)), _cross(link.com, force)
        )
        if i + 1 < n:  # what the child pulls on, moved into this frame
            f_child = _mv(rel_rot[i + 1], f_next)
            force = _vadd(force, f_child)
            moment = _vadd(moment, _mv(rel_rot[i + 1], n_next), _cross(rel_pos[i + 1], f_child))
        for f_ext, point in external[i]:
            force = _vadd(force, _neg(f_ext))
            moment = _vadd(moment, _neg(_cross(point, f_ext)))
        about_hinge = _vadd(moment, _neg(_cross(link.anchor, force)))
        tau[i] = _add(
            _dot(link.axis, about_hinge), _mul(link.damping, qd[i]), _mul(link.armature, qdd[i])
        )
        f_next, n_next = force, moment
    return tau
