"""baxter_jax: batched, differentiable energy of S-curve joint trajectories of the 7-DOF Baxter arm.

Public API (everything else may change without notice):
    Evaluator, Task, EnergyReport        the cost and constraints (energy.py)
    ArmParams, JOINT_NAMES, COEFFICIENT_SETS, box_bounds   parameters with their sources (params.py)
    joint_states, arrival_error_deg      S-curve trajectories (trajectory.py)
    torque_fn, dh_frames                 inverse dynamics backends (dynamics.py)
    mjcf_xml, mj_model, ASSET_PATH       the MJCF model (model.py)
    calibrate_spring_stiffness           the spring calibration (calibrate.py)
    make_problem, Formulation, optimize  the optimization problem and its runner (problem.py, optimize.py)
    validate_coefficients, bounds_violations, cpu_compiler_options
"""

from .calibrate import calibrate_spring_stiffness
from .dynamics import dh_frames, torque_fn
from .energy import (
    EnergyReport,
    Evaluator,
    Task,
    bounds_violations,
    cpu_compiler_options,
    validate_coefficients,
)
from .model import ASSET_PATH, mj_model, mjcf_xml
from .optimize import optimize
from .params import COEFFICIENT_SETS, JOINT_NAMES, ArmParams, box_bounds
from .problem import Formulation, make_problem
from .trajectory import arrival_error_deg, joint_states

__all__ = [
    "ASSET_PATH",
    "COEFFICIENT_SETS",
    "JOINT_NAMES",
    "ArmParams",
    "EnergyReport",
    "Evaluator",
    "Formulation",
    "Task",
    "arrival_error_deg",
    "bounds_violations",
    "box_bounds",
    "calibrate_spring_stiffness",
    "cpu_compiler_options",
    "dh_frames",
    "joint_states",
    "make_problem",
    "mj_model",
    "mjcf_xml",
    "optimize",
    "torque_fn",
    "validate_coefficients",
]
__version__ = "0.1.0"
