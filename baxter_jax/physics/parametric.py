"""The model's physical parameters as a traced input: inverse dynamics differentiable in them.

:class:`ModelParams` is a pytree of the parameters the study does not publish (docs/identification.md):
per-link mass scale (mass and rotational inertia scaled together), COM offsets in DH frame i,
per-joint armature (reflected rotor inertia) and viscous damping, and the S1 spring stiffness.
:func:`torque_with_params` is the fused Newton-Euler of :mod:`baxter_jax.physics.rnea` on the
compiled MJCF of a base :class:`~baxter_jax.params.ArmParams`, with these numbers entering as
arrays instead of constants, so ``jax.grad``/``jacfwd`` reach them. At
``ModelParams.default(arm)`` the torques equal the constant-folded backend's (every change is an
exact ``x * 1.0`` or ``x + 0.0``); :func:`arm_params` is the same model as an ``ArmParams``, whose
MJCF C MuJoCo can check (tests/test_identify.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from baxter_jax import params
from baxter_jax.params import ArmParams
from baxter_jax.physics import rnea
from baxter_jax.physics.model import mj_model

__all__ = [
    "FIELDS",
    "ModelParams",
    "arm_params",
    "com_extent_boxes",
    "inertia_triangle_margin",
    "torque_with_params",
]

# The pytree's fields with their shapes and units, in the order of ``ModelParams.flat``.
FIELDS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("mass_scale", (7,)),
    ("com_offset_m", (7, 3)),
    ("armature_kg_m2", (7,)),
    ("damping_N_m_s_rad", (7,)),
    ("spring_stiffness_N_m", ()),
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModelParams:
    """Physical parameters of the arm relative to a base ``ArmParams`` (a pytree of arrays).

    mass_scale (7,): factor on link i's mass and on its inertia about the COM (1 = the base);
    com_offset_m (7, 3): added to link i's COM, in DH frame i (m); armature_kg_m2 (7,) and
    damping_N_m_s_rad (7,): joint armature and viscous damping (absolute values, MuJoCo's
    definitions); spring_stiffness_N_m (): the S1 spring's k (absolute; moment K_s = k a b).
    """

    mass_scale: Array
    com_offset_m: Array
    armature_kg_m2: Array
    damping_N_m_s_rad: Array
    spring_stiffness_N_m: Array

    @classmethod
    def default(cls, arm: ArmParams | None = None, dtype=None) -> ModelParams:
        """The base model itself: scales 1, offsets 0, the arm's own armature, damping and k."""
        arm = arm or ArmParams()
        dtype = dtype or jnp.result_type(float)
        return cls(
            jnp.ones(7, dtype),
            jnp.zeros((7, 3), dtype),
            jnp.asarray(arm.armature, dtype),
            jnp.asarray(arm.damping, dtype),
            jnp.asarray(arm.spring_stiffness, dtype),
        )

    @property
    def flat(self) -> Array:
        """All 43 numbers as one vector, in the order of :data:`FIELDS`."""
        return jnp.concatenate([jnp.ravel(getattr(self, name)) for name, _ in FIELDS])

    @classmethod
    def from_flat(cls, x: Array) -> ModelParams:
        """Inverse of :attr:`flat`."""
        out, i = {}, 0
        for name, shape in FIELDS:
            size = int(np.prod(shape))
            out[name] = jnp.reshape(x[i : i + size], shape)
            i += size
        return cls(**out)

    def to_dict(self) -> dict[str, object]:
        """Plain lists (JSON), the field names as keys."""
        return {name: np.asarray(getattr(self, name)).tolist() for name, _ in FIELDS}

    @classmethod
    def from_dict(cls, d: dict[str, object], dtype=None) -> ModelParams:
        dtype = dtype or jnp.result_type(float)
        return cls(**{name: jnp.asarray(d[name], dtype) for name, _ in FIELDS})


def arm_params(model: ModelParams, arm: ArmParams | None = None) -> ArmParams:
    """The ``ArmParams`` of a (concrete) ModelParams on a base arm: the same model as plain numbers."""
    arm = arm or ArmParams()
    s = np.asarray(model.mass_scale, np.float64)
    com = np.asarray(arm.com) + np.asarray(model.com_offset_m, np.float64)
    return arm.replace(
        mass=tuple(float(m * k) for m, k in zip(arm.mass, s)),
        com=tuple(tuple(map(float, c)) for c in com),
        inertia_diag=tuple(tuple(float(x * k) for x in row) for row, k in zip(arm.inertia_diag, s)),
        armature=tuple(map(float, np.asarray(model.armature_kg_m2, np.float64))),
        damping=tuple(map(float, np.asarray(model.damping_N_m_s_rad, np.float64))),
        spring_stiffness=float(model.spring_stiffness_N_m),
    )


def _parametric_chain(chain: rnea.Chain, model: ModelParams) -> rnea.Chain:
    """The chain with the model's numbers as arrays (exact zeros of the constants kept as zeros)."""
    links = []
    for i, link in enumerate(chain.links):
        s = model.mass_scale[i]
        links.append(
            dataclasses.replace(
                link,
                mass=link.mass * s,
                com=tuple(link.com[k] + model.com_offset_m[i, k] for k in range(3)),
                inertia=tuple(tuple(rnea.scale(x, s) for x in row) for row in link.inertia),
                damping=model.damping_N_m_s_rad[i],
                armature=model.armature_kg_m2[i],
            )
        )
    if len(chain.springs) != 1:
        raise ValueError(f"the parametric model expects the S1 spring tendon, got {chain.springs}")
    spring = dataclasses.replace(chain.springs[0], stiffness=model.spring_stiffness_N_m)
    return dataclasses.replace(chain, links=tuple(links), springs=(spring,))


def torque_with_params(arm: ArmParams | None = None, dtype=None):
    """Inverse dynamics ``tau(q, qd, qdd, model)`` for (..., 7) states and a :class:`ModelParams`.

    The base arm's MJCF supplies the kinematics and the inertial constants that ``model``
    scales and shifts; the spring geometry (a, b) and gravity stay the base arm's. Returns
    (..., 7) torques (N m) of ``dtype`` (default: the states' dtype).
    """
    chain = rnea.chain_from_model(mj_model(arm or ArmParams()))

    def torque(q: Array, qd: Array, qdd: Array, model: ModelParams) -> Array:
        q, qd, qdd = jnp.broadcast_arrays(q, qd, qdd)
        out_dtype = dtype or q.dtype
        model = jax.tree_util.tree_map(lambda x: jnp.asarray(x, out_dtype), model)
        columns = [[x[..., j] for j in range(params.N_JOINTS)] for x in (q, qd, qdd)]
        tau = rnea.inverse_dynamics(_parametric_chain(chain, model), *columns, jnp.cos, jnp.sin)
        shape = q.shape[:-1]
        return jnp.stack([jnp.broadcast_to(jnp.asarray(t, out_dtype), shape) for t in tau], -1)

    return torque


def com_extent_boxes(
    arm: ArmParams | None = None, radius_m: float = 0.08
) -> tuple[np.ndarray, np.ndarray]:
    """Where a link's COM may physically lie: (lower, upper), each (7, 3), in DH frame i (m).

    The axis-aligned box around link i's skeleton (the origin of frame i-1, the origin of frame
    i and the next joint's offset d_{i+1} along z_i, all in frame i), grown by ``radius_m`` plus
    the next link offset a_{i+1} (the tube's radius; Baxter's links are about 0.1-0.16 m across).
    Link 7 (wrist and hand) reaches from the W1 axis to the end-effector site.
    """
    arm = arm or ArmParams()
    lower, upper = np.zeros((7, 3)), np.zeros((7, 3))
    for i in range(params.N_JOINTS):
        a, d, alpha = arm.dh_a[i], arm.dh_d[i], arm.dh_alpha[i]
        prev_origin = np.array([-a, -d * np.sin(alpha), -d * np.cos(alpha)])
        nxt = i + 1 < params.N_JOINTS
        next_joint = np.array([0.0, 0.0, arm.dh_d[i + 1] if nxt else 0.0])
        pad = radius_m + (arm.dh_a[i + 1] if nxt else 0.0)
        pts = np.stack([prev_origin, np.zeros(3), next_joint])
        lower[i], upper[i] = pts.min(0) - pad, pts.max(0) + pad
    return lower, upper


def inertia_triangle_margin(model: ModelParams, arm: ArmParams | None = None) -> np.ndarray:
    """min over the three triangle inequalities I_a + I_b - I_c of each link, (7,) (kg m^2).

    Positive where the scaled inertia diagonal is that of a physical body (a scale s > 0 keeps
    the base's margins times s).
    """
    arm = arm or ArmParams()
    diag = np.asarray(arm.inertia_diag) * np.asarray(model.mass_scale)[:, None]
    total = diag.sum(1, keepdims=True)
    return np.min(total - 2 * diag, axis=1)
