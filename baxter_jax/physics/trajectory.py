"""S-curve joint trajectories theta(t) = A tanh(B t^C) + D (docs/trajectories.md) and their analytic derivatives.

The study's angles are degrees; these functions return radians. Every function broadcasts over any
leading batch shape of B and C (..., 7). Powers of t are written so that their derivatives with
respect to C stay finite at t = 0 (d t^C / dC = t^C ln t, which is 0 * -inf there under naive autodiff).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

DEG = jnp.pi / 180.0


def _safe_pow(t: Array, e: Array) -> Array:
    """t**e for t >= 0 with finite derivatives in e at t = 0 (the limit 0 for e > 0, 1 for e = 0)."""
    positive = t > 0
    t_safe = jnp.where(positive, t, 1.0)
    at_zero = jnp.where(e > 0, 0.0, jnp.where(e == 0, 1.0, jnp.inf))
    return jnp.where(positive, jnp.exp(e * jnp.log(t_safe)), at_zero)


def s_curve(B: Array, C: Array, t: Array, start_deg: Array, end_deg: Array) -> tuple[Array, ...]:
    """Angle (rad), velocity (rad/s) and acceleration (rad/s^2) of one S-curve, elementwise.

    Every argument broadcasts with every other (one joint's coefficients and move, times in s),
    so the same arithmetic serves the batched grid of :func:`joint_states` and the per-candidate
    vectors of the fused kernel (:mod:`baxter_jax.physics.pallas_kernel`).
    """
    A = (end_deg - start_deg) * DEG
    t_cm2 = _safe_pow(t, C - 2.0)  # t^(C-2); t^(C-1) and t^C follow by multiplying by t
    u = B * t_cm2 * t * t
    du = B * C * t_cm2 * t
    ddu = B * C * (C - 1.0) * t_cm2
    th = jnp.tanh(u)
    sech2 = 1.0 - th * th
    q = A * th + start_deg * DEG
    qd = A * sech2 * du
    qdd = A * sech2 * (ddu - 2.0 * th * du * du)
    return q, qd, qdd


def joint_states(
    B: Array, C: Array, t: Array, start_deg: Array, end_deg: Array
) -> tuple[Array, Array, Array]:
    """Joint angle, velocity and acceleration of the S-curves at times t.

    B, C: (..., 7); t: (T,) or (..., T) in s; start_deg, end_deg: (7,) or (..., 7) in degrees;
    the leading shapes broadcast. Returns q (rad), qd (rad/s), qdd (rad/s^2), each (..., T, 7).
    """
    return s_curve(
        B[..., None, :],
        C[..., None, :],
        jnp.asarray(t)[..., :, None],
        jnp.asarray(start_deg)[..., None, :],
        jnp.asarray(end_deg)[..., None, :],
    )


def arrival_error_deg(
    B: Array, C: Array, t_final: float | Array, start_deg: Array, end_deg: Array
) -> Array:
    """|theta_i(t_f) - end_i| = |A_i| (1 - tanh(B_i t_f^C_i)) in degrees, (..., 7).

    t_final: a number or an array (...) in s; start_deg, end_deg: (7,) or (..., 7) in degrees.
    """
    if not isinstance(t_final, (int, float)):
        t_final = jnp.asarray(t_final)[..., None]
    return jnp.abs(end_deg - start_deg) * (1.0 - jnp.tanh(B * t_final**C))
