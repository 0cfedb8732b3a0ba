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
"""

from baxter_jax.energy import (
    EnergyReport,
    Evaluator,
    Move,
    Task,
    bounds_violations,
    constrained_objective,
    constraint_vector,
    cpu_compiler_options,
    energy_report,
    penalty,
    valid_inputs,
    validate_coefficients,
)
from baxter_jax.params import COEFFICIENT_SETS, JOINT_NAMES, ArmParams, box_bounds
from baxter_jax.physics.dynamics import dh_frames, torque_fn
from baxter_jax.physics.model import ASSET_PATH, mj_model, mjcf_xml
from baxter_jax.physics.parametric import ModelParams, torque_with_params
from baxter_jax.physics.trajectory import arrival_error_deg, joint_states
from baxter_jax.problem import Formulation, make_problem
from baxter_jax.studies import learn
from baxter_jax.studies.calibrate import calibrate_spring_stiffness
from baxter_jax.studies.optimization import optimize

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
