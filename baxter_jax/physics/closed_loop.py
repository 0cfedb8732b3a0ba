"""Baxter's joint PD loop on the C MuJoCo scene: control laws, the closed loop and its measurements.

Control laws (pure array functions: numpy in, numpy out; jax in, jax out), S0 ... W2:
- `pd`:             tau = Kp (q_ref - q) + Kd (qd_ref - qd)
- `pd-gravity`:     pd + g(q), the holding torque at the measured q (inverse dynamics at zero velocity
                    and acceleration: gravity minus the spring's help); Baxter's own default
- `pd-feedforward`: pd + the inverse-dynamics torque of the reference (q_ref, qd_ref, qdd_ref)
then saturated at the torque limits. In this loop the inverse dynamics is `mujoco.mj_inverse` on
the contact-free arm model (`model.mj_model`).

Physics step dt (the scene's timestep), MuJoCo's Euler integrator, start at rest at q_ref(0),
N = t_f / dt steps. Step k applies tau_k, computed from the state (q_k, qd_k) at its start, and
the energy is sum_k sum_i |tau_k,i qd_k,i| dt.

This module needs numpy, SciPy and C MuJoCo only, not JAX: the simulated experiment runs its
closed loops in worker processes that import nothing else (:mod:`baxter_jax.physics.control`
adds the S-curve reference, computed with JAX, and the batched MJX rollout).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import mujoco
import numpy as np
import scipy.signal

from baxter_jax import params
from baxter_jax.choices import CONTROLLERS, DEFAULT_CONTROLLER
from baxter_jax.params import ArmParams
from baxter_jax.physics import model, scene

# Zero-phase 4th-order Butterworth low-pass on the executed joint velocities before differentiating
# twice for the jerk: it removes the step-to-step noise of the Euler integration but keeps the lightly
# damped PD loops' ringing (1-20 Hz, docs/simulation.md), which is real motion.
JERK_FILTER_HZ = 50.0
Arr = Any  # the laws take and return numpy or JAX arrays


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


def run(
    mj: mujoco.MjModel,
    t: np.ndarray,
    q_ref: np.ndarray,
    qd_ref: np.ndarray,
    qdd_ref: np.ndarray,
    *,
    controller: str = DEFAULT_CONTROLLER,
    gains: Gains | None = None,
    arm: ArmParams | None = None,
) -> Rollout:
    """Run the reference q_ref, qd_ref, qdd_ref (N + 1, 7) at the step times t (N + 1,) in closed
    loop on the C MuJoCo scene `mj` (its timestep is dt). The object (if the scene has one)
    starts at rest where the scene puts it."""
    check_controller(controller)
    gains = gains or Gains()
    dt = float(mj.opt.timestep)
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


def peak_jerk_rad_s3(qd_rad_s: np.ndarray, dt: float) -> np.ndarray:
    """Peak |jerk| (rad/s^3) per joint, (7,), of sampled velocities (T, 7) low-passed at JERK_FILTER_HZ."""
    cutoff = min(JERK_FILTER_HZ, 0.4 / dt)  # below Nyquist for coarse steps
    b, a = scipy.signal.butter(4, cutoff, fs=1.0 / dt)
    smooth = scipy.signal.filtfilt(b, a, qd_rad_s, axis=0)
    jerk = np.gradient(np.gradient(smooth, dt, axis=0), dt, axis=0)
    return np.max(np.abs(jerk), axis=0)


def measurements(r: Rollout) -> dict[str, Any]:
    """Measured energy, tracking, saturation, jerk and the object's verdict of a rollout (JSON-able)."""
    power = r.tau_Nm * r.qd_rad_s[:-1]
    per_joint = np.sum(np.abs(power), axis=0) * r.dt
    err = np.abs(r.q_rad - r.q_ref_rad)
    out: dict[str, Any] = {
        "measured_energy_J": float(per_joint.sum()),
        "measured_energy_per_joint_J": per_joint.tolist(),
        "max_tracking_error_deg": np.degrees(err.max(axis=0)).tolist(),
        "final_error_deg": np.degrees(err[-1]).tolist(),
        "saturated_steps": int(r.saturated.any(axis=1).sum()),
        "saturated_steps_per_joint": r.saturated.sum(axis=0).tolist(),
        "peak_abs_torque_Nm": np.max(np.abs(r.tau_Nm), axis=0).tolist(),
        "peak_abs_power_W": np.max(np.abs(power), axis=0).tolist(),
        "peak_jerk_rad_s3": peak_jerk_rad_s3(r.qd_rad_s, r.dt).tolist(),
        "reference_peak_jerk_rad_s3": np.max(
            np.abs(np.gradient(r.qdd_ref_rad_s2, r.dt, axis=0)), axis=0
        ).tolist(),
    }
    if r.object_qpos is None:
        out["collision"] = None
        return out
    touching = np.nonzero(r.contact_force_N > 0)[0]
    out["collision"] = {
        "first_contact_s": float(r.t_s[touching[0]]) if touching.size else None,
        "contact_steps": int(touching.size),
        "peak_contact_force_N": float(r.contact_force_N.max()),
        "object_displacement_m": float(
            np.linalg.norm(r.object_qpos[-1, :3] - r.object_qpos[0, :3])
        ),
        "min_hand_clearance_m": float(r.hand_gap_m.min()),
    }
    return out


def scene_run(job: dict[str, Any], keep: bool) -> tuple[Rollout | None, dict[str, Any], int, float]:
    """One closed loop on a fresh scene, as a worker process runs it: ``job`` holds the scene's
    ``arm``, ``clearance_m``, ``with_object`` and ``dt``, the reference ``t``, ``q_ref``,
    ``qd_ref``, ``qdd_ref`` and the loop's ``controller`` and ``gains``. Returns the rollout (None
    unless ``keep``), its :func:`measurements`, its number of steps and the loop's seconds."""
    t0 = time.perf_counter()
    mj = scene.scene_model(
        job["arm"], clearance_m=job["clearance_m"], with_object=job["with_object"]
    )
    mj.opt.timestep = job["dt"]
    r = run(
        mj,
        job["t"],
        job["q_ref"],
        job["qd_ref"],
        job["qdd_ref"],
        controller=job["controller"],
        gains=job["gains"],
        arm=job["arm"],
    )
    return (r if keep else None), measurements(r), r.t_s.size, time.perf_counter() - t0
