"""Baxter's joint PD loop in closed loop with MuJoCo: control laws, a C MuJoCo and a batched MJX rollout.

Control laws (pure array functions: numpy in, numpy out; jax in, jax out), S0 ... W2:
- `pd`:             tau = Kp (q_ref - q) + Kd (qd_ref - qd)
- `pd-gravity`:     pd + g(q), the holding torque at the measured q (inverse dynamics at zero velocity
                    and acceleration: gravity minus the spring's help); Baxter's own default
- `pd-feedforward`: pd + the inverse-dynamics torque of the reference (q_ref, qd_ref, qdd_ref)
then saturated at the torque limits. The inverse dynamics is the project's model everywhere: in the C
loop `mujoco.mj_inverse` on the contact-free arm model (`model.mj_model`), in the MJX rollout the
`rnea` backend (`dynamics.torque_fn`), which equals it to 1e-12 (tests/test_dynamics.py).

Both rollouts: physics step dt (1 ms), MuJoCo's Euler integrator, the reference evaluated at every
step (or held at `hold_hz`), start at rest at q_ref(0), N = t_f / dt steps. Step k applies tau_k,
computed from the state (q_k, qd_k) at its start, and the energy is sum_k sum_i |tau_k,i qd_k,i| dt.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints a Warp notice to stdout
    from mujoco import mjx

from baxter_jax import params
from baxter_jax.params import ArmParams
from baxter_jax.physics import model, scene, trajectory
from baxter_jax.physics.dynamics import torque_fn

Arr = np.ndarray | jax.Array  # the laws take and return either kind
CONTROLLERS = ("pd", "pd-gravity", "pd-feedforward")
DEFAULT_CONTROLLER = "pd-gravity"


@dataclasses.dataclass(frozen=True)
class Gains:
    """Joint PD gains: kp in N m/rad, kd in N m s/rad, (7,) each (default: baxter_simulator's)."""

    kp: tuple[float, ...] = params.PD_KP_NM_RAD
    kd: tuple[float, ...] = params.PD_KD_NM_S_RAD

    def __post_init__(self) -> None:
        for name in ("kp", "kd"):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != params.N_JOINTS or not all(
                math.isfinite(v) and v >= 0 for v in values
            ):
                raise ValueError(f"Gains.{name} needs 7 finite values >= 0, got {values}")
            object.__setattr__(self, name, values)


def check_controller(controller: str) -> None:
    """Raise for an unknown controller mode."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; expected one of {CONTROLLERS}")


def pd_torque(q: Arr, qd: Arr, q_ref: Arr, qd_ref: Arr, kp: Arr, kd: Arr) -> Arr:
    """PD torque (N m), (..., 7): Kp (q_ref - q) + Kd (qd_ref - qd); angles in rad, rates in rad/s."""
    return kp * (q_ref - q) + kd * (qd_ref - qd)


def saturate(tau: Arr, limit: Arr) -> tuple[Arr, Arr]:
    """Torques clipped to +-limit and the mask of clipped entries, both (..., 7)."""
    return tau.clip(-limit, limit), abs(tau) > limit


def control_torque(
    controller: str,
    q: Arr,
    qd: Arr,
    q_ref: Arr,
    qd_ref: Arr,
    kp: Arr,
    kd: Arr,
    model_torque: Arr,
    limit: Arr,
) -> tuple[Arr, Arr]:
    """Applied torque (N m) and saturation mask, (..., 7), of one controller mode.

    model_torque: g(q) for `pd-gravity`, the reference's inverse dynamics for `pd-feedforward`;
    not used by `pd`.
    """
    tau = pd_torque(q, qd, q_ref, qd_ref, kp, kd)
    if controller != "pd":
        tau = tau + model_torque
    return saturate(tau, limit)


def hold_steps(dt: float, hold_hz: float | None) -> int:
    """Physics steps per reference sample: 1 (every step) or 1 / (hold_hz dt), which must be whole."""
    if hold_hz is None:
        return 1
    ratio = 1.0 / (hold_hz * dt)
    if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
        raise ValueError(
            f"hold_hz = {hold_hz} Hz must divide the physics rate 1/dt = {1 / dt:g} Hz into whole steps"
        )
    return round(ratio)


def n_steps(t_final_s: float, dt: float) -> int:
    """Physics steps N of a run: t_f / dt, which must be whole."""
    ratio = t_final_s / dt
    if not (dt > 0 and abs(ratio - round(ratio)) < 1e-9 * max(1.0, ratio)):
        raise ValueError(f"dt = {dt} s must divide t_f = {t_final_s} s into whole steps")
    return round(ratio)


def reference(B, C, t_s, start_deg, end_deg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The S-curve reference in float64 numpy: q (rad), qd (rad/s), qdd (rad/s^2), each (T, 7).

    B, C: (7,); t_s: (T,) in s. Computed in 64-bit whatever the JAX precision setting.
    """
    with jax.enable_x64(True):
        out = trajectory.joint_states(
            jnp.asarray(B, jnp.float64),
            jnp.asarray(C, jnp.float64),
            jnp.asarray(t_s, jnp.float64),
            jnp.asarray(start_deg, jnp.float64),
            jnp.asarray(end_deg, jnp.float64),
        )
        return tuple(np.asarray(x, np.float64) for x in out)


class InverseDynamics:
    """The model's inverse dynamics for single states in C MuJoCo (mj_inverse, contact-free arm)."""

    def __init__(self, arm: ArmParams | None = None) -> None:
        self.model = model.mj_model(arm)
        self.data = mujoco.MjData(self.model)
        d = self.data  # its arrays, bound once: a closed loop calls this every step
        self._io = d.qpos, d.qvel, d.qacc, d.qfrc_inverse

    def __call__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """tau (7,) in N m of q (rad), qd (rad/s), qdd (rad/s^2), (7,) each."""
        qpos, qvel, qacc, tau = self._io
        qpos[:] = q
        qvel[:] = qd
        qacc[:] = qdd
        mujoco.mj_inverse(self.model, self.data)
        return tau.copy()


@dataclasses.dataclass(frozen=True)
class Rollout:
    """Per-step record of a C MuJoCo run; N steps, the state at the start of each (plus the end).

    t_s (N,); q_rad, qd_rad_s (N + 1, 7) (row N: the state at t_f); q_ref_rad, qd_ref_rad_s,
    qdd_ref_rad_s2 (N + 1, 7), the reference as sent (held, if so); tau_Nm (N, 7) applied;
    saturated (N, 7) bool; object_qpos (N + 1, 7) or None; contact_force_N (N,) the normal force of
    the hand-object contact in step k (0: none); hand_gap_m (N,) the hand-cube distance at the start
    of step k (negative: penetration) or None without the object.
    """

    dt: float
    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    q_ref_rad: np.ndarray
    qd_ref_rad_s: np.ndarray
    qdd_ref_rad_s2: np.ndarray
    tau_Nm: np.ndarray
    saturated: np.ndarray
    object_qpos: np.ndarray | None
    contact_force_N: np.ndarray
    hand_gap_m: np.ndarray | None


def step_references(
    B, C, start_deg, end_deg, t_final_s: float, dt: float, hold_hz: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step times (N + 1,) and the reference sent at each, q, qd, qdd (N + 1, 7), float64."""
    n = n_steps(t_final_s, dt)
    k = np.arange(n + 1)
    held = (k // hold_steps(dt, hold_hz)) * hold_steps(dt, hold_hz)
    t = k * dt
    q, qd, qdd = reference(B, C, held * dt, start_deg, end_deg)
    return t, q, qd, qdd


def rollout_c(
    mj: mujoco.MjModel,
    B,
    C,
    *,
    controller: str = DEFAULT_CONTROLLER,
    gains: Gains | None = None,
    start_deg=params.START_DEG,
    end_deg=params.END_DEG,
    t_final_s: float = params.T_FINAL_S,
    hold_hz: float | None = None,
    arm: ArmParams | None = None,
    reference_override: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Rollout:
    """Run one trajectory in closed loop on the C MuJoCo scene `mj` (its timestep is dt).

    B, C: (7,). `reference_override`: q, qd, qdd (N + 1, 7) to send instead of the S-curve (a planted
    or rate-limited target). The object (if the scene has one) starts at rest where the scene puts it.
    """
    check_controller(controller)
    gains = gains or Gains()
    dt = float(mj.opt.timestep)
    t, q_ref, qd_ref, qdd_ref = step_references(B, C, start_deg, end_deg, t_final_s, dt, hold_hz)
    if reference_override is not None:
        q_ref, qd_ref, qdd_ref = (np.asarray(x, np.float64) for x in reference_override)
        if q_ref.shape != t.shape + (params.N_JOINTS,):
            raise ValueError(f"reference_override needs ({t.size}, 7) arrays, got {q_ref.shape}")
    n = t.size - 1
    inverse = InverseDynamics(arm)
    kp, kd = np.asarray(gains.kp), np.asarray(gains.kd)
    limit = np.asarray(params.TORQUE_LIMIT_NM)
    zeros = np.zeros(params.N_JOINTS)
    has_object = mj.nbody > params.N_JOINTS + 1
    d = mujoco.MjData(mj)
    d.qpos[: params.N_JOINTS] = q_ref[0]
    mujoco.mj_forward(mj, d)
    hand = mj.geom(scene.HAND_GEOM).id
    obj = mj.geom(scene.OBJECT_GEOM).id if has_object else -1
    q = np.empty((n + 1, params.N_JOINTS))
    qd = np.empty_like(q)
    tau = np.empty((n, params.N_JOINTS))
    sat = np.empty((n, params.N_JOINTS), bool)
    obj_qpos = np.empty((n + 1, 7)) if has_object else None
    force = np.zeros(n)
    gap = np.empty(n) if has_object else None
    wrench = np.zeros(6)
    # The loop is Python around C calls: MjData's arrays are bound once (views of its buffers),
    # so a step costs the physics and the controller's arithmetic, not attribute lookups.
    nj = params.N_JOINTS
    qpos, qvel, ctrl = d.qpos, d.qvel, d.ctrl
    arm_q, arm_qd = qpos[:nj], qvel[:nj]
    obj_q = qpos[nj:]
    for k in range(n):
        q[k] = arm_q
        qd[k] = arm_qd
        if controller == "pd-gravity":
            tau_model = inverse(q[k], zeros, zeros)
        elif controller == "pd-feedforward":
            tau_model = inverse(q_ref[k], qd_ref[k], qdd_ref[k])
        else:
            tau_model = zeros
        tau[k], sat[k] = control_torque(
            controller, q[k], qd[k], q_ref[k], qd_ref[k], kp, kd, tau_model, limit
        )
        ctrl[:] = tau[k]
        if has_object:
            obj_qpos[k] = obj_q
        mujoco.mj_step(mj, d)
        if has_object:  # mj_step leaves the kinematics of the state at the step's start
            gap[k] = scene.hand_object_gap_m(mj, d, geoms=(hand, obj))
        if d.ncon:  # the contacts of step k, detected at its start
            pairs = d.contact.geom
            for i in range(pairs.shape[0]):
                g0, g1 = pairs[i]
                if (g0 == hand and g1 == obj) or (g0 == obj and g1 == hand):
                    mujoco.mj_contactForce(mj, d, i, wrench)
                    force[k] += wrench[0]
    q[n] = arm_q
    qd[n] = arm_qd
    if has_object:
        obj_qpos[n] = obj_q
    return Rollout(dt, t[:-1], q, qd, q_ref, qd_ref, qdd_ref, tau, sat, obj_qpos, force, gap)


# ---- batched MJX rollout --------------------------------------------------------------------


def _cast(tree, dtype):
    """Every floating-point leaf of a pytree as `dtype` (MJX's model and data are float64 numpy)."""

    def cast(x):
        if isinstance(x, (np.ndarray, jax.Array)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype) if isinstance(x, jax.Array) else x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


class MjxRollout:
    """Closed-loop runs of many candidates at once in MJX: reductions only, no per-step arrays.

    Built once for a controller, gains, task, dt and dtype on the contact-free scene (arm, hand,
    floor: the object only matters for the collision verdict, which the C loop measures). `__call__`
    takes B, C (n, 7) and returns numpy arrays: measured_energy_J (n,), energy_per_joint_J (n, 7),
    max_tracking_error_rad (n, 7), final_error_rad (n, 7), saturated_steps (n, 7), peak_abs_torque_Nm
    (n, 7), and with `record_q` the joint angles q_rad (n, N + 1, 7) (a check of the physics, which
    stacks every step: for short runs only). `compiler_options` go to `jax.jit` (on XLA:CPU, MJX
    wants fusion off: `energy.cpu_compiler_options('mjx')`). Candidates run in jitted chunks of
    `chunk_size` (the last padded), so memory is bounded by chunk x state, independent of the number
    of steps. Jerk and the object's verdict are measured by the C loop only.
    """

    def __init__(
        self,
        *,
        controller: str = DEFAULT_CONTROLLER,
        gains: Gains | None = None,
        start_deg=params.START_DEG,
        end_deg=params.END_DEG,
        t_final_s: float = params.T_FINAL_S,
        dt: float = params.SIM_TIMESTEP_S,
        hold_hz: float | None = None,
        dtype=jnp.float32,
        chunk_size: int = 256,
        arm: ArmParams | None = None,
        compiler_options: dict[str, str] | None = None,
        record_q: bool = False,
    ) -> None:
        check_controller(controller)
        if dtype == jnp.float64 and not jax.config.jax_enable_x64:
            raise ValueError("a float64 MJX rollout needs jax_enable_x64")
        gains = gains or Gains()
        self.controller, self.dtype, self.chunk_size = controller, dtype, int(chunk_size)
        self.record_q = record_q
        self.n_steps = n_steps(t_final_s, dt)
        self.t_final_s, self.dt = t_final_s, dt
        hold = hold_steps(dt, hold_hz)
        mj = scene.scene_model(arm, with_object=False)
        mj.opt.timestep = dt
        mx = _cast(mjx.put_model(mj), dtype)
        d0 = _cast(mjx.make_data(mx), dtype)  # make_data, not put_data: x64 integer fields
        torque = torque_fn("rnea", arm or ArmParams(), dtype)
        kp, kd = jnp.asarray(gains.kp, dtype), jnp.asarray(gains.kd, dtype)
        limit = jnp.asarray(params.TORQUE_LIMIT_NM, dtype)
        start, end = jnp.asarray(start_deg, dtype), jnp.asarray(end_deg, dtype)
        zeros = jnp.zeros(params.N_JOINTS, dtype)

        def ref(B, C, k):
            t = ((k // hold) * hold).astype(dtype) * jnp.asarray(dt, dtype)
            q, qd, qdd = trajectory.joint_states(B, C, t[None], start, end)
            return q[0], qd[0], qdd[0]

        def single(B, C):
            def body(carry, k):
                q, qd, energy, max_err, n_sat, peak = carry
                q_ref, qd_ref, qdd_ref = ref(B, C, k)
                if controller == "pd-gravity":
                    tau_model = torque(q, zeros, zeros)
                elif controller == "pd-feedforward":
                    tau_model = torque(q_ref, qd_ref, qdd_ref)
                else:
                    tau_model = zeros
                tau, sat = control_torque(
                    controller, q, qd, q_ref, qd_ref, kp, kd, tau_model, limit
                )
                # A fresh data each step carries only (qpos, qvel): under x64 mjx.step returns some
                # tendon fields as int64, which would change the scan carry's type.
                d = mjx.step(mx, d0.replace(qpos=q, qvel=qd, ctrl=tau))
                carry = (
                    d.qpos.astype(dtype),
                    d.qvel.astype(dtype),
                    energy + jnp.abs(tau * qd) * dt,
                    jnp.maximum(max_err, jnp.abs(q - q_ref)),
                    n_sat + sat.astype(jnp.int32),
                    jnp.maximum(peak, jnp.abs(tau)),
                )
                return carry, (q if record_q else None)

            q0 = ref(B, C, jnp.asarray(0))[0]
            init = (q0, zeros, zeros, zeros, jnp.zeros(params.N_JOINTS, jnp.int32), zeros)
            steps = jnp.arange(self.n_steps)
            (q, _, energy, max_err, n_sat, peak), qs = jax.lax.scan(body, init, steps)
            final = jnp.abs(q - ref(B, C, jnp.asarray(self.n_steps))[0])
            out = (energy, jnp.maximum(max_err, final), final, n_sat, peak)
            return out + ((jnp.concatenate([qs, q[None]]),) if record_q else ())

        self._chunk = jax.jit(jax.vmap(single), compiler_options=compiler_options)

    def __call__(self, B, C) -> dict[str, np.ndarray]:
        """Reductions of the closed-loop runs of candidates B, C (n, 7); see the class docstring."""
        B = np.atleast_2d(np.asarray(B, np.float64))
        C = np.atleast_2d(np.asarray(C, np.float64))
        n = B.shape[0]
        size = min(self.chunk_size, n)
        pad = (-n) % size
        B = np.concatenate([B, np.repeat(B[-1:], pad, 0)])
        C = np.concatenate([C, np.repeat(C[-1:], pad, 0)])
        parts = [
            self._chunk(
                jnp.asarray(B[i : i + size], self.dtype), jnp.asarray(C[i : i + size], self.dtype)
            )
            for i in range(0, B.shape[0], size)
        ]
        names = (
            "energy_per_joint_J",
            "max_tracking_error_rad",
            "final_error_rad",
            "saturated_steps",
            "peak_abs_torque_Nm",
        ) + (("q_rad",) if self.record_q else ())
        out = {
            k: np.concatenate([np.asarray(p[i]) for p in parts])[:n] for i, k in enumerate(names)
        }
        out["measured_energy_J"] = out["energy_per_joint_J"].sum(axis=-1)
        return out
