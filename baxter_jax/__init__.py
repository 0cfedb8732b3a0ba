"""baxter_jax: batched, differentiable energy of S-curve joint trajectories of the 7-DOF Baxter arm.

Public API (everything else may change without notice):
    Evaluator, Task, EnergyReport        the cost and constraints (energy.py)
    Move, energy_report, valid_inputs    pure functions of (B, C, move) for jit/vmap/grad (energy.py)
    constraint_vector, constrained_objective, penalty    the strict constraints (energy.py)
    ArmParams, JOINT_NAMES, COEFFICIENT_SETS, box_bounds   parameters with their sources (params.py)
    joint_states, arrival_error_deg      S-curve trajectories (physics/trajectory.py)
    torque_fn, dh_frames                 inverse dynamics backends (physics/dynamics.py)
    ModelParams, torque_with_params      model parameters as a traced input (physics/parametric.py)
    mjcf_xml, mj_model, ASSET_PATH       the MJCF model (physics/model.py)
    calibrate_spring_stiffness           the spring calibration (studies/calibrate.py)
    make_problem, Formulation            the optimization problem (problem.py)
    optimize                             one optimization run (studies/optimization.py)
    learn                                the amortized trajectory policy (studies/learn.py)
    validate_coefficients, bounds_violations, cpu_compiler_options

Importing the package is cheap: each name is imported from its module on first use (PEP 562),
so a process that needs only part of the library (the closed-loop workers of the simulated
experiment: numpy and C MuJoCo) does not pay for JAX.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> the module that owns it
_OWNERS = {
    **dict.fromkeys(
        (
            "EnergyReport",
            "Evaluator",
            "Move",
            "Task",
            "bounds_violations",
            "constrained_objective",
            "constraint_vector",
            "cpu_compiler_options",
            "energy_report",
            "penalty",
            "valid_inputs",
            "validate_coefficients",
        ),
        "baxter_jax.energy",
    ),
    **dict.fromkeys(
        ("COEFFICIENT_SETS", "JOINT_NAMES", "ArmParams", "box_bounds"), "baxter_jax.params"
    ),
    "dh_frames": "baxter_jax.physics.dynamics",
    "torque_fn": "baxter_jax.physics.dynamics",
    "ASSET_PATH": "baxter_jax.physics.model",
    "mj_model": "baxter_jax.physics.model",
    "mjcf_xml": "baxter_jax.physics.model",
    "ModelParams": "baxter_jax.physics.parametric",
    "torque_with_params": "baxter_jax.physics.parametric",
    "arrival_error_deg": "baxter_jax.physics.trajectory",
    "joint_states": "baxter_jax.physics.trajectory",
    "Formulation": "baxter_jax.problem",
    "make_problem": "baxter_jax.problem",
    "learn": "baxter_jax.studies.learn",  # a module
    "calibrate_spring_stiffness": "baxter_jax.studies.calibrate",
    "optimize": "baxter_jax.studies.optimization",
}


def __getattr__(name: str) -> Any:
    owner = _OWNERS.get(name)
    if owner is None:  # a subpackage or module, e.g. baxter_jax.params
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as error:
            if error.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    module = importlib.import_module(owner)
    value = module if owner.endswith(f".{name}") else getattr(module, name)
    globals()[name] = value  # the next access is a plain lookup
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "ASSET_PATH",
    "COEFFICIENT_SETS",
    "JOINT_NAMES",
    "ArmParams",
    "EnergyReport",
    "Evaluator",
    "Formulation",
    "ModelParams",
    "Move",
    "Task",
    "arrival_error_deg",
    "bounds_violations",
    "box_bounds",
    "calibrate_spring_stiffness",
    "constrained_objective",
    "constraint_vector",
    "cpu_compiler_options",
    "dh_frames",
    "energy_report",
    "joint_states",
    "learn",
    "make_problem",
    "mj_model",
    "mjcf_xml",
    "optimize",
    "penalty",
    "torque_fn",
    "torque_with_params",
    "valid_inputs",
    "validate_coefficients",
]
__version__ = "0.1.0"
