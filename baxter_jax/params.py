"""Every number of the model, the task and the study, each with its source.

Sources:
  [T2]  Bagheri & Naseradinmousavi 2017, Table 2 (masses, inertia diagonals).
  [T3]  the study's Table 3 (joint ranges, start/end angles, nominal B and C = Table 4).
  [T5]  the study's Table 5 (optimal coefficients of GA and GlobalSearch).
  [E11] the study's Eqs. 11-15 (box bounds), Eqs. 17-18 (variable scaling).
  [URDF] Rethink Robotics' baxter_description URDF.
  [DOC] a modelling decision of this project, explained in docs/ (model.md, cost-and-constraints.md).

Angles in the study's tables are degrees; everything else is SI.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

JOINT_NAMES: tuple[str, ...] = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
N_JOINTS = 7
GRAVITY_M_S2 = 9.81  # [DOC] along -z0 (DH base frame = world frame)

# --- Standard DH table of the left arm, T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i) [DOC docs/model.md].
DH_A_M = (0.069, 0.0, 0.069, 0.0, 0.010, 0.0, 0.0)
DH_D_M = (0.27035, 0.0, 0.36435, 0.0, 0.37429, 0.0, 0.3945)
DH_ALPHA_RAD = (
    -math.pi / 2,
    math.pi / 2,
    -math.pi / 2,
    math.pi / 2,
    -math.pi / 2,
    math.pi / 2,
    0.0,
)
DH_THETA_OFFSET_RAD = (0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0)  # theta_i = q_i + offset_i

# --- Inertial parameters.
# [T2] masses; the study's link-4 row swaps mass and Ixx (0.007116 kg, 2.07206 kg m^2); the URDF's
# lower elbow (2.07206 kg, Ixx 0.00711582686) fixes the row.
LINK_MASS_KG = (5.7005, 3.2269, 4.3127, 2.07206, 2.2466, 1.6097, 0.6747)
# [URDF] COMs re-expressed in DH frame i (links 1-6 agree with Smith et al., ICMA 2016). Link 7 is the
# combined wrist + hand COM of the URDF in frame 7 (0.3945 m past the W1 axis, hence z < 0); its mass is
# Table 2's 0.6747 kg, so the extra 0.13 kg (likely the gripper) sits at that COM: a documented compromise.
LINK_COM_M = (
    (-0.05117, 0.07908, 0.00086),
    (0.00269, -0.00529, 0.06845),
    (-0.07176, 0.08149, 0.00132),
    (0.00159, -0.01117, 0.02618),
    (-0.01168, 0.13111, 0.00460),
    (0.00697, 0.00600, 0.06048),
    (0.00514, 0.00096, -0.23180),
)
# [T2] inertia diagonals about the COM, already permuted from the URDF link axes into DH frame-i axes
# (links 1, 3, 5: (Ixx, Izz, Iyy); links 2, 4, 6: (Iyy, Izz, Ixx); link 7 unchanged). Products of inertia
# are dropped, as in the study (link 1's Ixz is 13 % of its Ixx).
LINK_INERTIA_DIAG_KG_M2 = (
    (0.047091, 0.035959, 0.037669),
    (0.027885, 0.020787, 0.011752),
    (0.026617, 0.012480, 0.028443),
    (0.013182, 0.009268, 0.007116),
    (0.016677, 0.003746, 0.016754),
    (0.007005, 0.005527, 0.003876),
    (0.005142, 0.005455, 0.006109),
)

# --- S1 counterbalance spring [DOC docs/model.md]: zero-free-length spring between a point a from the S1 axis on
# link 1 (-y1) and a point b along the upper arm on link 2 (+z2). Adds +k a b cos(q2) to the S1 torque.
SPRING_A_M = 0.05
SPRING_B_M = 0.30
# Calibrated stiffness (N/m): the smallest positive k for which the nominal trajectory's energy equals
# the study's 29.771 J with every other default (MJX backend, float64, t_f = 12 s, 1201 samples,
# trapezoid). Obtained with `baxter-jax calibrate-spring` (baxter_jax/calibrate.py); rerun it after any
# change to the model or the defaults.
SPRING_STIFFNESS_N_M = 1370.6734591366373  # roots found: 1370.67, 7320.07 N/m; smallest taken

# --- Limits.
TORQUE_LIMIT_NM = (50.0, 50.0, 50.0, 50.0, 15.0, 15.0, 15.0)  # [URDF] manufacturer's effort limits
VELOCITY_LIMIT_RAD_S = (1.5, 1.5, 1.5, 1.5, 4.0, 4.0, 4.0)  # [URDF]
JOINT_RANGE_DEG = (  # [T3]
    (-97.5, 90.0),
    (-80.0, 60.0),
    (-170.0, 170.0),
    (0.0, 150.0),
    (-170.0, 170.0),
    (-90.0, 115.0),
    (-170.0, 170.0),
)
# [DOC docs/cost-and-constraints.md] every joint within 0.5 deg of its end point at t_f.
ARRIVAL_TOLERANCE_DEG = 0.5
# [DOC docs/cost-and-constraints.md] weight w of the strict preset's exact penalty
# w * sum_k (v_k + v_k^2) on the normalized violations (J per unit of violation).
PENALTY_WEIGHT_J = 100.0

# --- The study's task [T3]: theta_i(t) = A_i tanh(B_i t^C_i) + D_i (degrees), A = end - start, D = start.
START_DEG = (-97.2070, -71.1694, -10.3052, 46.9775, -29.2676, 19.1382, -67.7417)
END_DEG = (29.5312, -21.5338, 0.1099, 50.2954, 35.7935, 59.5459, -156.9287)
T_FINAL_S = 12.0  # [DOC docs/cost-and-constraints.md] defaults
N_SAMPLES = 1201

# --- Coefficient sets.
NOMINAL_B = (0.0172, 0.0169, 0.0171, 0.0173, 0.0168, 0.0170, 0.0171)  # [T3]/Table 4
NOMINAL_C = (2.6530, 2.6480, 2.6476, 2.6390, 2.6503, 2.6410, 2.6515)
PAPER_GA_B = (0.009, 0.025, 0.009, 0.0202, 0.025, 0.0102, 0.0115)  # [T5]
PAPER_GA_C = (2.4, 4.0959, 3.5250, 2.9073, 4.1, 2.9273, 2.4)
PAPER_GS_B = (0.009, 0.025, 0.009, 0.0091, 0.025, 0.009, 0.009)  # [T5]
PAPER_GS_C = (2.4, 4.0999, 3.5228, 3.3691, 4.1, 3.0361, 2.4001)

# --- Box bounds [E11] (Eqs. 11-15) and the rounded box that Table 5 suggests [DOC docs/presets.md].
B_MIN = tuple(v * 1e-4 for v in (88, 89, 88.5, 89, 86.5, 89.3, 89))
B_MAX = tuple(v * 1e-4 for v in (245, 261, 252, 248, 253, 260, 251))
C_MIN = (2.35, 2.19, 2.36, 2.27, 2.18, 2.35, 2.29)
C_MAX = (4.09, 4.2, 4.10, 4.20, 4.20, 4.30, 4.11)
PAPER_T5_B_BOX = (0.009, 0.025)
PAPER_T5_C_BOX = (2.4, 4.1)
B_SCALE = 1e4  # [E11] Eqs. 17-18: the study optimizes B*1e4 and C*1e2
C_SCALE = 1e2

# --- What the study reports [DOC docs/study.md]; compared side by side, never fitted (except E_nominal -> k).
STUDY_NOMINAL_ENERGY_J = 29.771
STUDY_GS_ENERGY_J = 23.7268
STUDY_GA_ENERGY_J = 23.7338
STUDY_GA_EVALUATIONS = 20400
STUDY_GS_EVALUATIONS = 87560
STUDY_GA_WALL_S = 11855.0
STUDY_GS_WALL_S = 58020.0

COEFFICIENT_SETS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "nominal": (NOMINAL_B, NOMINAL_C),
    "paper-ga": (PAPER_GA_B, PAPER_GA_C),
    "paper-gs": (PAPER_GS_B, PAPER_GS_C),
}


@dataclasses.dataclass(frozen=True)
class ArmParams:
    """Physical parameters of the arm model (the source of the MJCF and of the Lagrangian route).

    Lengths in m, masses in kg, inertias in kg m^2, spring stiffness in N/m.
    """

    dh_a: tuple[float, ...] = DH_A_M
    dh_d: tuple[float, ...] = DH_D_M
    dh_alpha: tuple[float, ...] = DH_ALPHA_RAD
    dh_theta_offset: tuple[float, ...] = DH_THETA_OFFSET_RAD
    mass: tuple[float, ...] = LINK_MASS_KG
    com: tuple[tuple[float, float, float], ...] = LINK_COM_M
    inertia_diag: tuple[tuple[float, float, float], ...] = LINK_INERTIA_DIAG_KG_M2
    spring_stiffness: float = SPRING_STIFFNESS_N_M
    spring_a: float = SPRING_A_M
    spring_b: float = SPRING_B_M
    gravity: float = GRAVITY_M_S2
    damping: tuple[float, ...] = (0.0,) * N_JOINTS  # N m s/rad, off by default [DOC docs/model.md]
    armature: tuple[float, ...] = (0.0,) * N_JOINTS  # kg m^2, off by default

    def __post_init__(self) -> None:
        for name in ("dh_a", "dh_d", "dh_alpha", "dh_theta_offset", "mass", "damping", "armature"):
            if len(getattr(self, name)) != N_JOINTS:
                raise ValueError(
                    f"ArmParams.{name} needs {N_JOINTS} values, got {getattr(self, name)}"
                )
        if any(m <= 0 for m in self.mass):
            raise ValueError(f"ArmParams.mass must be positive, got {self.mass}")
        if not (math.isfinite(self.spring_stiffness) and self.spring_stiffness >= 0):
            raise ValueError(
                f"spring stiffness must be a finite number >= 0 N/m, got {self.spring_stiffness}"
            )

    @property
    def spring_moment_Nm(self) -> float:
        """K_s = k a b: the amplitude of the spring's S1 torque k a b cos(q2)."""
        return self.spring_stiffness * self.spring_a * self.spring_b

    def replace(self, **changes) -> ArmParams:
        return dataclasses.replace(self, **changes)


def box_bounds(preset: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(B_lo, B_hi, C_lo, C_hi), each (7,), of a formulation preset: 'paper'/'strict' or 'paper-t5'."""
    if preset in ("paper", "strict"):
        return (np.array(B_MIN), np.array(B_MAX), np.array(C_MIN), np.array(C_MAX))
    if preset == "paper-t5":
        ones = np.ones(N_JOINTS)
        return (
            PAPER_T5_B_BOX[0] * ones,
            PAPER_T5_B_BOX[1] * ones,
            PAPER_T5_C_BOX[0] * ones,
            PAPER_T5_C_BOX[1] * ones,
        )
    raise ValueError(f"unknown preset {preset!r}; expected one of 'paper', 'paper-t5', 'strict'")


# --- Simulated experiment (the study's Section 3): Baxter's joint PD position loop in MuJoCo.
# Gains of Rethink Robotics' own simulator, baxter_simulator,
# baxter_sim_hardware/config/baxter_sim_controllers.yaml, left-arm position controller, S0 ... W2
# (its I gain of 0.01 is left out).
PD_KP_NM_RAD = (200.0, 800.0, 300.0, 500.0, 200.0, 100.0, 100.0)
PD_KD_NM_S_RAD = (5.0, 10.0, 0.1, 0.1, 0.1, 0.1, 0.1)
SIM_TIMESTEP_S = 0.001  # physics step; MuJoCo's Euler integrator
REFERENCE_HOLD_HZ = 100.0  # optional zero-order hold of the reference, the exported CSV's rate
# Hand: a massless collision box standing in for Baxter's electric gripper, from the URDF hand frame
# (0.165 m before the end-effector site, see LINK_COM_M) to the finger tips at the site; half sizes
# along frame-7 x, y, z. The finger span (0.1 m along y) is an estimate of the parallel gripper.
HAND_HALF_SIZE_M = (0.02, 0.05, 0.0825)
# Target object: a light cube on a box-shaped stand (MJX has no box-cylinder collision).
OBJECT_HALF_SIZE_M = 0.03  # 6 cm cube
OBJECT_MASS_KG = 0.1
STAND_HALF_WIDTH_M = 0.05  # 10 cm square stand top
FLOOR_HEIGHT_M = -0.9  # the arm model's floor plane, below the pedestal top (z0 = 0)
# Placement rule (docs/simulation.md): gap between hand and cube at the goal pose, along the gripper's
# approach axis; the default and the sweep.
OBJECT_CLEARANCE_M = 0.02
CLEARANCE_SWEEP_M = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05)
# The study's experiment: its GS optimum measured on the robot, next to STUDY_GS_ENERGY_J in theory
# (Eq. 23); its nominal hits the target object at about 7 s; Fig. 10's snapshot times.
STUDY_EQ23_MEASURED_ENERGY_J = 23.7224
STUDY_CONTACT_TIME_S = 7.0
STUDY_SNAPSHOT_TIMES_S = (2.0, 5.0, 6.0, 7.0)
