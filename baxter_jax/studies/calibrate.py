"""Calibrate the S1 spring stiffness k so that the nominal trajectory's energy equals the study's.

The spring's generalized force is exactly linear in k (MuJoCo: -k (L - 0) dL/dq), so the torques of
the nominal trajectory for any k are tau(0) + k (tau(1) - tau(0)). Two model evaluations give E(k) on a
fine grid; the first sign change of E(k) - E_study brackets the smallest positive root, which Brent's
method refines. A fresh model with the root as its stiffness then re-evaluates E to confirm it.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

from baxter_jax import params
from baxter_jax.energy import Evaluator, Task
from baxter_jax.params import ArmParams


def calibrate_spring_stiffness(
    target_energy_J: float = params.STUDY_NOMINAL_ENERGY_J,
    *,
    task: Task | None = None,
    arm: ArmParams | None = None,
    backend: str = "mjx",
    dtype: str = "float64",
    k_max_N_m: float = 2e4,
    grid_points: int = 4001,
) -> dict:
    """Smallest positive k (N/m) with E_nominal(k) = target, every other setting at its default.

    Returns k, all roots found on [0, k_max], E(0), and E re-evaluated by a model built with k.
    """
    arm = arm or ArmParams()
    B, C = (np.array(v) for v in params.COEFFICIENT_SETS["nominal"])
    evs = [
        Evaluator(task, arm.replace(spring_stiffness=k), backend=backend, dtype=dtype)
        for k in (0.0, 1.0)
    ]
    traj0, traj1 = (ev.trajectory(B, C) for ev in evs)
    tau0, dtau = traj0["tau_Nm"], traj1["tau_Nm"] - traj0["tau_Nm"]
    qd = traj0["qd_rad_s"]
    dt = evs[0].task.t_final_s / (evs[0].task.n_samples - 1)

    def energy(k: float) -> float:
        power = np.abs((tau0 + k * dtau) * qd)
        return float(dt * (power.sum() - 0.5 * (power[0].sum() + power[-1].sum())))

    grid = np.linspace(0.0, k_max_N_m, grid_points)
    residual = np.array([energy(k) - target_energy_J for k in grid])
    brackets = np.nonzero(np.sign(residual[:-1]) != np.sign(residual[1:]))[0]
    if brackets.size == 0:
        raise RuntimeError(
            f"E_nominal(k) never reaches {target_energy_J} J for k in [0, {k_max_N_m}] N/m "
            f"(min {residual.min() + target_energy_J:.4f} J)"
        )
    roots = [
        brentq(lambda k: energy(k) - target_energy_J, grid[i], grid[i + 1], xtol=1e-12, rtol=1e-15)
        for i in brackets
    ]
    k = roots[0]
    check = Evaluator(task, arm.replace(spring_stiffness=k), backend=backend, dtype=dtype)
    e_check = float(check.evaluate(B, C).energy_J)
    return {
        "spring_stiffness_N_m": k,
        "spring_moment_Nm": k * arm.spring_a * arm.spring_b,
        "roots_N_m": roots,
        "target_energy_J": target_energy_J,
        "energy_at_k0_J": energy(0.0),
        "energy_at_k_reevaluated_J": e_check,
        "relative_error": abs(e_check - target_energy_J) / target_energy_J,
        "backend": backend,
        "dtype": dtype,
    }
