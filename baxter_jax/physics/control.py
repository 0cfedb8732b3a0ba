"""Baxter's joint PD loop in closed loop with MuJoCo: the S-curve reference, a C MuJoCo and a batched MJX rollout.

The control laws, the C loop and its measurements are :mod:`baxter_jax.physics.closed_loop`'s
(which needs no JAX); their names are re-exported here. The inverse dynamics is the project's
model everywhere: in the C loop `mujoco.mj_inverse` on the contact-free arm model
(`model.mj_model`), in the MJX rollout the `rnea` backend (`dynamics.torque_fn`), which equals it
to 1e-12 (tests/test_dynamics.py).

Both rollouts: physics step dt (1 ms), MuJoCo's Euler integrator, the reference evaluated at every
step (or held at `hold_hz`), start at rest at q_ref(0), N = t_f / dt steps. Step k applies tau_k,
computed from the state (q_k, qd_k) at its start, and the energy is sum_k sum_i |tau_k,i qd_k,i| dt.
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints a Warp notice to stdout
    from mujoco import mjx

from baxter_jax import params
from baxter_jax.params import ArmParams
from baxter_jax.physics import closed_loop, scene, trajectory
from baxter_jax.physics.closed_loop import (
    CONTROLLERS,
    DEFAULT_CONTROLLER,
    Gains,
    InverseDynamics,
    Rollout,
    check_controller,
    control_torque,
    hold_steps,
    n_steps,
    pd_torque,
    saturate,
)
from baxter_jax.physics.dynamics import torque_fn

__all__ = [
    "CONTROLLERS",
    "DEFAULT_CONTROLLER",
    "Gains",
    "InverseDynamics",
    "MjxRollout",
    "Rollout",
    "check_controller",
    "control_torque",
    "hold_steps",
    "loop_references",
    "n_steps",
    "pd_torque",
    "reference",
    "rollout_c",
    "saturate",
    "step_references",
]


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
    dt = float(mj.opt.timestep)
    t, q_ref, qd_ref, qdd_ref = loop_references(
        B, C, start_deg, end_deg, t_final_s, dt, hold_hz, reference_override
    )
    return closed_loop.run(
        mj, t, q_ref, qd_ref, qdd_ref, controller=controller, gains=gains, arm=arm
    )


def loop_references(
    B,
    C,
    start_deg,
    end_deg,
    t_final_s: float,
    dt: float,
    hold_hz: float | None,
    reference_override: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What a closed loop sends: the step times (N + 1,) and q, qd, qdd (N + 1, 7), float64 — the
    S-curve of :func:`step_references`, or `reference_override` (checked against the steps)."""
    t, q_ref, qd_ref, qdd_ref = step_references(B, C, start_deg, end_deg, t_final_s, dt, hold_hz)
    if reference_override is not None:
        q_ref, qd_ref, qdd_ref = (np.asarray(x, np.float64) for x in reference_override)
        if q_ref.shape != t.shape + (params.N_JOINTS,):
            raise ValueError(f"reference_override needs ({t.size}, 7) arrays, got {q_ref.shape}")
    return t, q_ref, qd_ref, qdd_ref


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
