"""Which model did the study use? Sensitivity of the study's numbers to the unpublished parameters,
and their identification from the published energies (docs/identification.md).

The study publishes three energies of its model (nominal 29.771 J, Table 5 GA 23.7338 J and GS
23.7268 J) but not the armature, damping, mass distribution or spring it used. With the model's
parameters as a traced input (:mod:`baxter_jax.physics.parametric`) every reported result is a
differentiable function of them:

- :func:`study_results`: E at the three coefficient sets, the savings, the nominal's per-joint
  shares, the projected gradient at the Table 5 GS point on the paper-t5 box and dE/dB at the
  nominal, for one ModelParams (pure, traceable);
- :func:`local_sensitivity` and :func:`sobol_sensitivity`: derivatives at our model and Sobol'
  indices over the ranges of :data:`RANGES`;
- :func:`identify`: per family of parameters, the valid parameter set closest to ours (the
  distance of :func:`distance`) that reproduces the three energies, with optax from a multistart;
- :func:`headline_in_model`: the study's headline results (Table 5 savings, optima, the
  coefficients' sensitivity ranking) re-run in a model, for the models of :func:`headline_models`;
- :func:`identification_study` (in memory), :func:`write_identification` (a folder) and
  :func:`identification_section` (the report section, Markdown lines), used by
  `baxter-jax identify` and by the `identify` stage of `baxter-jax reproduce`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import Array

from baxter_jax import params
from baxter_jax.energy import Task, energy_report
from baxter_jax.params import ArmParams
from baxter_jax.physics import parametric
from baxter_jax.physics.parametric import ModelParams
from baxter_jax.sensitivity import sobol_analyze, sobol_design
from baxter_jax.util.io import write_figure_atomic

__all__ = [
    "BOUNDED_FAMILIES",
    "FAMILIES",
    "RANGES",
    "RESULT_NAMES",
    "TARGETS_J",
    "Identified",
    "distance",
    "family_mask",
    "headline_in_model",
    "headline_models",
    "identification_section",
    "identification_study",
    "identify",
    "local_sensitivity",
    "ours_summary",
    "parameter_names",
    "plausibility",
    "run_identification",
    "sobol_sensitivity",
    "study_results",
    "study_section",
    "write_identification",
]

SETS = ("nominal", "paper-ga", "paper-gs")
TARGETS_J = {
    "nominal": params.STUDY_NOMINAL_ENERGY_J,
    "paper-ga": params.STUDY_GA_ENERGY_J,
    "paper-gs": params.STUDY_GS_ENERGY_J,
}
_SPRING_LEVER_M2 = params.SPRING_A_M * params.SPRING_B_M  # K_s = k a b

# Plausible ranges (docs/identification.md justifies each): the Sobol' box and the distance's scales.
RANGES = {
    "mass_scale": (0.9, 1.1),  # masses +-10 %
    "com_offset_m": (-0.02, 0.02),  # COMs +-2 cm per axis
    "armature_kg_m2": (0.0, 0.5),
    "damping_N_m_s_rad": (0.0, 2.0),
    "spring_moment_Nm": (0.0, 60.0),  # K_s = k a b
}
# Each parameter's scale in the distance: its plausible range's half-width (masses, COMs) or width.
_SCALES = {
    "mass_scale": 0.1,
    "com_offset_m": 0.02,
    "armature_kg_m2": 0.5,
    "damping_N_m_s_rad": 2.0,
    "spring_stiffness_N_m": 60.0 / _SPRING_LEVER_M2,
}

# Families of free parameters; everything else stays at our model.
FAMILIES: dict[str, tuple[str, ...]] = {
    "armature": ("armature_kg_m2",),
    "damping": ("damping_N_m_s_rad",),
    "spring+masses": ("spring_stiffness_N_m", "mass_scale"),
    "coms": ("com_offset_m",),
    "all": tuple(name for name, _ in parametric.FIELDS),
    "all-in-ranges": tuple(name for name, _ in parametric.FIELDS),
}
# Families whose parameters are held inside the plausible ranges of RANGES (by construction).
BOUNDED_FAMILIES = ("all-in-ranges",)

RESULT_NAMES = (
    "E_nominal_J",
    "E_paper-ga_J",
    "E_paper-gs_J",
    "saving_ga_percent",
    "saving_gs_percent",
    *(f"share_{j}" for j in params.JOINT_NAMES),
)
# Table 5 GS coordinates within this fraction of the paper-t5 box's width count as on the bound.
_ACTIVE_TOL = 1e-3


def parameter_names() -> tuple[str, ...]:
    """Names of the 43 entries of ``ModelParams.flat``: mass_scale_s0, com_offset_m_s0_x, ..."""
    out: list[str] = []
    for name, shape in parametric.FIELDS:
        if shape == ():
            out.append(name)
        elif len(shape) == 1:
            out += [f"{name}_{j}" for j in params.JOINT_NAMES]
        else:
            out += [f"{name}_{j}_{ax}" for j in params.JOINT_NAMES for ax in "xyz"]
    return tuple(out)


def family_mask(fields: Sequence[str]) -> np.ndarray:
    """(43,) bool: the flat entries of the named ModelParams fields."""
    unknown = set(fields) - {name for name, _ in parametric.FIELDS}
    if unknown:
        raise ValueError(f"unknown parameter fields {sorted(unknown)}")
    parts = [np.full(int(np.prod(shape)), name in fields) for name, shape in parametric.FIELDS]
    return np.concatenate(parts)


def _coefficients(dtype) -> tuple[Array, Array]:
    B = jnp.asarray([params.COEFFICIENT_SETS[s][0] for s in SETS], dtype)
    C = jnp.asarray([params.COEFFICIENT_SETS[s][1] for s in SETS], dtype)
    return B, C


def _active_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Which of the 14 Table 5 GS coordinates sit on the lower / upper bound of the paper-t5 box."""
    b_lo, b_hi, c_lo, c_hi = params.box_bounds("paper-t5")
    lo, hi = np.r_[b_lo, c_lo], np.r_[b_hi, c_hi]
    x = np.r_[params.PAPER_GS_B, params.PAPER_GS_C]
    tol = _ACTIVE_TOL * (hi - lo)
    return x - lo <= tol, hi - x <= tol


def study_results(
    model: ModelParams, torque, n_samples: int = params.N_SAMPLES
) -> dict[str, Array]:
    """The study's reported quantities in a model (pure; ``torque`` from
    :func:`~baxter_jax.physics.parametric.torque_with_params`).

    Returns energy_J (3,) at nominal, paper-ga, paper-gs; energy_per_joint_J (3, 7);
    saving_percent (2,) of GA and GS vs the nominal; share (7,) of the nominal's energy per
    joint; projected_gradient (14,): dE/d(B 1e4, C 1e2) at the Table 5 GS point projected on
    the paper-t5 box (J per scaled unit; 0 where stationary); dE_dB_nominal (7,) (J per unit B).
    """
    dtype = jnp.asarray(model.mass_scale).dtype
    B, C = _coefficients(dtype)
    fun = lambda q, qd, qdd: torque(q, qd, qdd, model)
    task = Task(n_samples=n_samples)

    def energy(b, c):
        return energy_report(b, c, task, torque=fun, n_samples=n_samples).energy_J

    report = energy_report(B, C, task, torque=fun, n_samples=n_samples)
    e = report.energy_J
    g_b, g_c = jax.grad(energy, argnums=(0, 1))(B[2], C[2])
    g = jnp.concatenate([g_b / params.B_SCALE, g_c / params.C_SCALE])
    at_lo, at_hi = _active_bounds()
    pg = jnp.where(at_lo, jnp.minimum(g, 0.0), jnp.where(at_hi, jnp.maximum(g, 0.0), g))
    dE_dB = jax.grad(energy)(B[0], C[0])
    return {
        "energy_J": e,
        "energy_per_joint_J": report.energy_per_joint_J,
        "saving_percent": 100.0 * (e[0] - e[1:]) / e[0],
        "share": report.energy_per_joint_J[0] / e[0],
        "projected_gradient": pg,
        "dE_dB_nominal": dE_dB,
    }


@functools.cache
def _compiled_study_results(n_samples: int):
    """:func:`study_results` of the default arm, jitted once per grid: the identification and
    :func:`ours_summary` share one compilation (it takes tens of seconds on a CPU)."""
    torque = parametric.torque_with_params()
    return jax.jit(lambda m: study_results(m, torque, n_samples))


def _result_vector(out: dict[str, Array]) -> Array:
    """The quantities of :data:`RESULT_NAMES` as one vector (12,)."""
    return jnp.concatenate([out["energy_J"], out["saving_percent"], out["share"]])


def _energies_only(model: ModelParams, torque, n_samples: int) -> Array:
    dtype = jnp.asarray(model.mass_scale).dtype
    B, C = _coefficients(dtype)
    fun = lambda q, qd, qdd: torque(q, qd, qdd, model)
    task = Task(n_samples=n_samples)
    report = energy_report(B, C, task, torque=fun, n_samples=n_samples)
    e = report.energy_J
    return jnp.concatenate([e, 100.0 * (e[0] - e[1:]) / e[0], report.energy_per_joint_J[0] / e[0]])


def local_sensitivity(
    n_samples: int = params.N_SAMPLES, arm: ArmParams | None = None
) -> dict[str, Any]:
    """d(result)/d(parameter) at our model for every result of :data:`RESULT_NAMES`.

    Returns ``values`` (12,), ``jacobian`` (12, 43) in result units per parameter unit, and
    ``effect_over_range`` (12, 43): the jacobian times the width of the parameter's plausible
    range (the linearized change across it; the spring in N/m spans 0-60 N m of moment).
    """
    dtype = jnp.result_type(float)
    torque = parametric.torque_with_params(arm)
    base = ModelParams.default(arm, dtype)

    def f(x):
        return _energies_only(ModelParams.from_flat(x), torque, n_samples)

    x0 = base.flat
    values, jac = jax.jit(lambda x: (f(x), jax.jacfwd(f)(x)))(x0)
    lo, hi = _sobol_box()
    return {
        "names": list(RESULT_NAMES),
        "parameters": list(parameter_names()),
        "values": np.asarray(values),
        "jacobian": np.asarray(jac),
        "effect_over_range": np.asarray(jac) * (hi - lo)[None, :],
    }


def _sobol_box() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (43,) of the plausible ranges, in the units of ``ModelParams.flat``."""
    lo, hi = [], []
    for name, shape in parametric.FIELDS:
        size = int(np.prod(shape))
        if name == "spring_stiffness_N_m":
            a, b = (v / _SPRING_LEVER_M2 for v in RANGES["spring_moment_Nm"])
        else:
            a, b = RANGES[name]
        lo.append(np.full(size, a))
        hi.append(np.full(size, b))
    return np.concatenate(lo), np.concatenate(hi)


def sobol_sensitivity(
    n: int = 256,
    seed: int = 0,
    n_samples: int = params.N_SAMPLES,
    chunk_size: int = 64,
    arm: ArmParams | None = None,
) -> dict[str, Any]:
    """Sobol' indices of every result of :data:`RESULT_NAMES` over the box of :data:`RANGES`.

    One Saltelli design (N base rows, 43 parameters, N (43 + 2) models), every model's three
    trajectories evaluated in batched, jitted chunks of models; indices from the project's
    estimator (:func:`~baxter_jax.sensitivity.sobol_analyze`). Returns ``results``: for each
    result name its :meth:`SobolResult.to_dict`, plus the design's size.
    """
    dtype = jnp.result_type(float)
    torque = parametric.torque_with_params(arm)
    lo, hi = _sobol_box()
    design = sobol_design(seed, lo, hi, n)
    points = design.points()
    f = jax.jit(jax.vmap(lambda x: _energies_only(ModelParams.from_flat(x), torque, n_samples)))
    m = points.shape[0]
    pad = (-m) % chunk_size
    padded = np.concatenate([points, np.repeat(points[-1:], pad, 0)])
    values = np.concatenate(
        [
            np.asarray(f(jnp.asarray(padded[i : i + chunk_size], dtype)))
            for i in range(0, padded.shape[0], chunk_size)
        ]
    )[:m]
    results = {}
    for k, name in enumerate(RESULT_NAMES):
        f_a, f_b, f_ab = design.split(values[:, k])
        results[name] = sobol_analyze(f_a, f_b, f_ab, names=parameter_names()).to_dict()
    return {"n_base": n, "n_models": m, "seed": seed, "results": results}


def distance(model: ModelParams) -> Array:
    """Weighted distance from our model: sqrt of the sum of squared changes, each over its scale.

    Scales: masses 0.1 (of the scale), COM 0.02 m per axis, armature 0.5 kg m^2, damping
    2 N m s/rad, spring 60 N m of moment (the plausible ranges of :data:`RANGES`); our model
    (scale 1, offset 0, no armature or damping, the calibrated spring) is at distance 0.
    """
    base = ModelParams.default(dtype=jnp.asarray(model.mass_scale).dtype)
    total = 0.0
    for name, _ in parametric.FIELDS:
        diff = (jnp.asarray(getattr(model, name)) - getattr(base, name)) / _SCALES[name]
        total = total + jnp.sum(diff**2)
    return jnp.sqrt(total)


def plausibility(model: ModelParams, arm: ArmParams | None = None) -> dict[str, Any]:
    """Physical validity and plausibility of a (concrete) ModelParams.

    ``valid``: masses and principal inertias above MuJoCo's ``mjMINVAL`` (1e-15; exp(z) of a z
    far below 0 gives a positive mass that no simulator accepts), the inertia triangle
    inequalities, each COM inside its link's extent
    (:func:`~baxter_jax.physics.parametric.com_extent_boxes`), armature, damping and spring >= 0.
    So a valid model is one MuJoCo builds (:func:`~baxter_jax.physics.parametric.arm_params`).
    ``within_ranges``: every parameter inside :data:`RANGES`. Both listed per check.
    """
    arm = arm or ArmParams()
    s = np.asarray(model.mass_scale)
    smallest = min(
        float(np.min(np.asarray(arm.mass) * s)),
        float(np.min(np.asarray(arm.inertia_diag) * s[:, None])),
    )
    com = np.asarray(arm.com) + np.asarray(model.com_offset_m)
    box_lo, box_hi = parametric.com_extent_boxes(arm)
    arm_ = np.asarray(model.armature_kg_m2)
    damp = np.asarray(model.damping_N_m_s_rad)
    k = float(model.spring_stiffness_N_m)
    moment = k * _SPRING_LEVER_M2
    eps = 1e-12
    checks = {
        "masses_positive": smallest > mujoco.mjMINVAL,
        "inertia_triangle": bool(np.all(parametric.inertia_triangle_margin(model, arm) >= 0)),
        "com_inside_link": bool(np.all((com >= box_lo - 1e-9) & (com <= box_hi + 1e-9))),
        "nonnegative": bool(np.all(arm_ >= -eps) and np.all(damp >= -eps) and k >= -eps),
    }
    off = np.asarray(model.com_offset_m)
    ranges = {
        "mass_scale": bool(np.all(np.abs(s - 1) <= 0.1 + eps)),
        "com_offset_m": bool(np.all(np.abs(off) <= 0.02 + eps)),
        "armature_kg_m2": bool(np.all(arm_ <= RANGES["armature_kg_m2"][1] + eps)),
        "damping_N_m_s_rad": bool(np.all(damp <= RANGES["damping_N_m_s_rad"][1] + eps)),
        "spring_moment_Nm": bool(moment <= RANGES["spring_moment_Nm"][1] + eps),
    }
    return {
        "valid": all(checks.values()),
        "within_ranges": all(ranges.values()),
        "checks": checks,
        "ranges": ranges,
        "spring_moment_Nm": moment,
    }


# ---- identification ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the identification's least squares (dimensionless residuals).

    energy_tol: relative energy error counted as one unit (1e-4: 3 mJ at 30 J); distance: weight
    of the squared :func:`distance` (the trade-off that picks the closest of many fits);
    stationarity: on |projected gradient at Table 5 GS| over ours; s0: on the S0-dominance hinge.
    The last two are second derivatives of the energy inside the least squares and compile
    slowly (minutes on a CPU); 0 (the default) leaves them out and :func:`identify` only reports
    them.
    """

    energy_tol: float = 1e-4
    distance: float = 1e-2
    stationarity: float = 0.0
    s0: float = 0.0


def _unconstrained_to_model(
    z: Array, mask: Array, bounded: Array, base: ModelParams, box
) -> ModelParams:
    """Map an unconstrained vector (43,) to a valid ModelParams; entries off the mask stay ``base``.

    Unbounded entries: mass scale exp(z); COM = the link's extent box through a sigmoid (always
    inside it); armature and damping softplus(z) (>= 0); spring k_0 exp(z). Bounded entries
    (``bounded`` True): a sigmoid onto the plausible range of :data:`RANGES`.
    """
    x0 = base.flat
    lo_c, hi_c, com0 = box
    parts = ModelParams.from_flat(z)
    com = lo_c + (hi_c - lo_c) * jax.nn.sigmoid(parts.com_offset_m)
    mapped = ModelParams(
        jnp.exp(parts.mass_scale),
        com - com0,
        jax.nn.softplus(parts.armature_kg_m2),
        jax.nn.softplus(parts.damping_N_m_s_rad),
        base.spring_stiffness_N_m * jnp.exp(parts.spring_stiffness_N_m),
    ).flat
    lo, hi = (jnp.asarray(v, z.dtype) for v in _sobol_box())
    in_range = lo + (hi - lo) * jax.nn.sigmoid(z)
    return ModelParams.from_flat(jnp.where(mask, jnp.where(bounded, in_range, mapped), x0))


def _model_to_unconstrained(model: ModelParams, box, bounded: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_unconstrained_to_model` (for starts given as parameters)."""
    lo_c, hi_c, com0 = box
    base_k = params.SPRING_STIFFNESS_N_M
    logit = lambda u: np.log(u / (1 - u))
    com = np.clip((com0 + np.asarray(model.com_offset_m) - lo_c) / (hi_c - lo_c), 1e-9, 1 - 1e-9)
    softplus_inv = lambda y: np.log(np.expm1(np.maximum(np.asarray(y), 1e-9)))
    free = np.asarray(
        ModelParams(
            np.log(np.asarray(model.mass_scale)),
            logit(com),
            softplus_inv(model.armature_kg_m2),
            softplus_inv(model.damping_N_m_s_rad),
            np.log(max(float(model.spring_stiffness_N_m), 1e-9) / base_k),
        ).flat
    )
    lo, hi = _sobol_box()
    u = np.clip((np.asarray(model.flat) - lo) / (hi - lo), 1e-3, 1 - 1e-3)
    return np.where(bounded, logit(u), free)


@dataclasses.dataclass(frozen=True)
class Identified:
    """One family's identified model and how well it explains the study's numbers."""

    family: str
    model: ModelParams
    energies_J: dict[str, float]
    residuals: dict[str, float]
    distance: float
    plausibility: dict[str, Any]
    fits: bool
    plausible: bool
    share: np.ndarray
    saving_percent: dict[str, float]
    projected_gradient_norm: float
    s0_dominates: bool
    loss: float
    n_starts: int
    n_steps: int

    def to_dict(self) -> dict[str, Any]:
        """The identified.json record of the family."""
        return {
            "family": self.family,
            "parameters": self.model.to_dict(),
            "energies_J": self.energies_J,
            "residuals": self.residuals,
            "distance": self.distance,
            "plausible": self.plausible,
            "fits": self.fits,
            "plausibility": self.plausibility,
            "energy_share": dict(zip(params.JOINT_NAMES, map(float, self.share))),
            "saving_percent": self.saving_percent,
            "projected_gradient_norm_J": self.projected_gradient_norm,
            "s0_dominates_dE_dB": self.s0_dominates,
            "loss": self.loss,
            "n_starts": self.n_starts,
            "n_steps": self.n_steps,
        }


def _s0_hinge(dE_dB: Array) -> Array:
    """max(0, max_{j != S0} |dE/dB_j| - |dE/dB_S0|) / |dE/dB_S0|: 0 where S0 leads."""
    g = jnp.abs(dE_dB)
    return jnp.maximum(jnp.max(g[1:]) - g[0], 0.0) / g[0]


def _least_squares(torque, base, box, target, scales, weights: Weights, n_samples: int, pg_ref):
    """The identification's residuals ``r(z, mask, bounded)`` and their Jacobian ``dr/dz``."""
    second_order = weights.stationarity > 0 or weights.s0 > 0

    def energy_residuals(model):
        e = _energies_only(model, torque, n_samples)[:3]
        return (e - target) / target / weights.energy_tol

    def distance_residuals(model):
        return math.sqrt(weights.distance) * (model.flat - base.flat) / scales

    def residuals(z, mask, bounded):
        model = _unconstrained_to_model(z, mask, bounded, base, box)
        if not second_order:
            return jnp.concatenate([energy_residuals(model), distance_residuals(model)])
        out = study_results(model, torque, n_samples)
        e = out["energy_J"]
        pg = jnp.linalg.norm(out["projected_gradient"]) / pg_ref
        return jnp.concatenate(
            [
                (e - target) / target / weights.energy_tol,
                distance_residuals(model),
                math.sqrt(weights.stationarity) * pg[None],
                math.sqrt(weights.s0) * _s0_hinge(out["dE_dB_nominal"])[None],
            ]
        )

    def jacobian(z, mask, bounded):
        """d residuals / dz. The 3 energy rows by reverse mode (3 passes back through the
        dynamics instead of one forward pass per parameter, 43), the cheap distance rows
        forward; with the second-order terms, all of it forward."""
        if second_order:
            return jax.jacfwd(residuals)(z, mask, bounded)
        to_model = lambda z: _unconstrained_to_model(z, mask, bounded, base, box)
        rows_e = jax.jacrev(lambda z: energy_residuals(to_model(z)))(z)
        rows_d = jax.jacfwd(lambda z: distance_residuals(to_model(z)))(z)
        return jnp.concatenate([rows_e, rows_d])

    return residuals, jacobian


def identify(
    families: Sequence[str] | dict[str, Any] = tuple(FAMILIES),
    *,
    targets_J: dict[str, float] | None = None,
    n_samples: int = params.N_SAMPLES,
    n_starts: int = 8,
    n_iterations: int = 60,
    seed: int = 0,
    weights: Weights = Weights(),
    fit_tolerance_J: float = 0.01,
    arm: ArmParams | None = None,
) -> list[Identified]:
    """Per family, the valid parameter set closest to ours that reproduces the target energies.

    families: names of :data:`FAMILIES` (those of :data:`BOUNDED_FAMILIES` held inside
    :data:`RANGES`), or a dict name -> ModelParams fields (or a (43,) bool mask of
    ``ModelParams.flat``), unbounded. Solves the nonlinear least squares of the residual vector
    [relative energy residuals / ``weights.energy_tol`` (3), sqrt(weights.distance) times the
    scaled parameter changes of :func:`distance` (43), optionally the stationarity and S0 terms]
    by Levenberg-Marquardt (exact Jacobians, the energy rows by reverse mode; fixed iterations,
    vmapped over ``n_starts`` starts: ours and random points of the plausible ranges) on unconstrained
    variables that keep every model valid (:func:`_unconstrained_to_model`). One compilation
    serves every family (the free entries are a traced mask). ``fits``: every energy within
    ``fit_tolerance_J``; ``plausible``: fits, valid and inside :data:`RANGES`.
    """
    targets_J = dict(TARGETS_J if targets_J is None else targets_J)
    target = jnp.asarray([targets_J[s] for s in SETS])
    arm = arm or ArmParams()
    dtype = jnp.result_type(float)
    torque = parametric.torque_with_params(arm)
    base = ModelParams.default(arm, dtype)
    box_lo, box_hi = parametric.com_extent_boxes(arm)
    box = tuple(jnp.asarray(v, dtype) for v in (box_lo, box_hi, np.asarray(arm.com)))
    box_np = tuple(np.asarray(b) for b in box)
    evaluate = (
        _compiled_study_results(n_samples)
        if arm == ArmParams()
        else jax.jit(lambda m: study_results(m, torque, n_samples))
    )
    ours = evaluate(base)
    pg_ref = float(jnp.linalg.norm(ours["projected_gradient"]))
    scales = jnp.concatenate(
        [jnp.full(int(np.prod(shape)), _SCALES[name]) for name, shape in parametric.FIELDS]
    )
    residuals, jacobian = _least_squares(
        torque, base, box, target, scales, weights, n_samples, pg_ref
    )

    def cost(z, mask, bounded):
        r = residuals(z, mask, bounded)
        return jnp.sum(r * r)

    def solve(z0, mask, bounded):
        """Levenberg-Marquardt with Marquardt's diagonal scaling, fixed length, masked columns."""
        eye = jnp.eye(z0.size, dtype=dtype)

        def step(carry, _):
            z, lam, c = carry
            r = residuals(z, mask, bounded)
            jac = jacobian(z, mask, bounded) * mask
            jtj = jac.T @ jac
            diag = jnp.where(mask, jnp.diag(jtj), 1.0)
            delta = -jnp.linalg.solve(jtj + lam * jnp.diag(diag) + 1e-12 * eye, jac.T @ r)
            delta = jnp.where(mask & jnp.isfinite(delta), delta, 0.0)
            c_new = cost(z + delta, mask, bounded)
            better = jnp.isfinite(c_new) & (c_new < c)
            z = jnp.where(better, z + delta, z)
            lam = jnp.where(better, jnp.maximum(lam / 3.0, 1e-9), jnp.minimum(lam * 4.0, 1e9))
            return (z, lam, jnp.where(better, c_new, c)), None

        init = (z0, jnp.asarray(1e-2, dtype), cost(z0, mask, bounded))
        (z, _, c), _ = jax.lax.scan(step, init, None, length=n_iterations)
        return z, c

    solve_starts = jax.jit(jax.vmap(solve, in_axes=(0, None, None)))
    custom = dict(families) if isinstance(families, dict) else {}
    if custom:
        named = custom
    else:
        unknown = [f for f in families if f not in FAMILIES]
        if unknown:
            raise ValueError(f"unknown families {unknown}; expected some of {tuple(FAMILIES)}")
        named = {f: FAMILIES[f] for f in families}
    rng = np.random.default_rng(seed)
    lo, hi = _sobol_box()
    # start "ours" with a little armature and damping: softplus is flat far below 0
    x_ours = np.asarray(base.flat) + np.where(
        family_mask(("armature_kg_m2", "damping_N_m_s_rad")), 1e-3, 0.0
    )
    out: list[Identified] = []
    for name, fields in named.items():
        mask_np = (
            np.asarray(fields, bool)
            if isinstance(fields, np.ndarray)
            else family_mask(tuple(fields))
        )
        x_starts = np.concatenate([x_ours[None], rng.uniform(lo, hi, (n_starts - 1, lo.size))])
        bounded_np = np.full(mask_np.size, name in BOUNDED_FAMILIES and name not in custom)
        starts = np.stack(
            [
                _model_to_unconstrained(ModelParams.from_flat(x), box_np, bounded_np)
                for x in x_starts
            ]
        )
        z_base = _model_to_unconstrained(base, box_np, bounded_np)
        starts = np.where(mask_np, starts, z_base)
        masks = (jnp.asarray(mask_np), jnp.asarray(bounded_np))
        zs, values = solve_starts(jnp.asarray(starts, dtype), *masks)
        values = np.asarray(values)
        best = int(np.argmin(np.where(np.isfinite(values), values, np.inf)))
        model = _unconstrained_to_model(zs[best], *masks, base, box)
        model = jax.tree_util.tree_map(np.asarray, model)
        res = jax.tree_util.tree_map(np.asarray, evaluate(model))
        energies = {s: float(e) for s, e in zip(SETS, res["energy_J"])}
        resid = {s: energies[s] - targets_J[s] for s in SETS}
        check = plausibility(model, arm)
        fits = all(abs(r) <= fit_tolerance_J for r in resid.values())
        out.append(
            Identified(
                family=name,
                model=model,
                energies_J=energies,
                residuals=resid,
                distance=float(distance(model)),
                plausibility=check,
                fits=fits,
                plausible=bool(fits and check["valid"] and check["within_ranges"]),
                share=res["share"],
                saving_percent=dict(
                    zip(("paper-ga", "paper-gs"), map(float, res["saving_percent"]))
                ),
                projected_gradient_norm=float(np.linalg.norm(res["projected_gradient"])),
                s0_dominates=bool(float(_s0_hinge(jnp.asarray(res["dE_dB_nominal"]))) == 0.0),
                loss=float(values[best]),
                n_starts=n_starts,
                n_steps=n_iterations,
            )
        )
    return out


def ours_summary(n_samples: int = params.N_SAMPLES, arm: ArmParams | None = None) -> dict:
    """Our model's values of what :func:`identify` reports (the families table's first row)."""
    dtype = jnp.result_type(float)
    base = ModelParams.default(arm, dtype)
    if arm is None or arm == ArmParams():
        evaluate = _compiled_study_results(n_samples)
    else:
        torque = parametric.torque_with_params(arm)
        evaluate = jax.jit(lambda m: study_results(m, torque, n_samples))
    res = jax.tree_util.tree_map(np.asarray, evaluate(base))
    energies = {s: float(e) for s, e in zip(SETS, res["energy_J"])}
    return {
        "energies_J": energies,
        "residuals": {s: energies[s] - TARGETS_J[s] for s in SETS},
        "share": res["share"],
        "saving_percent": dict(zip(("paper-ga", "paper-gs"), map(float, res["saving_percent"]))),
        "projected_gradient_norm_J": float(np.linalg.norm(res["projected_gradient"])),
        "dE_dB_nominal": res["dE_dB_nominal"],
    }


def _fmt_residuals(r: dict[str, float]) -> str:
    return " / ".join(f"{r[s]:+.4f}" for s in SETS)


def identification_section(
    identified: Sequence[dict[str, Any]],
    ours: dict[str, Any],
    *,
    sensitivity: dict[str, Any] | None = None,
    headline: dict[str, Any] | None = None,
) -> list[str]:
    """The report section "Which model explains the study's numbers" (Markdown lines).

    identified: the ``identified.json`` records (:meth:`Identified.to_dict`); ours:
    :func:`ours_summary`; sensitivity: optional ``{"local": local_sensitivity(...),
    "sobol": sobol_sensitivity(...)}``; headline: optional ``{model name:
    headline_in_model(...)}`` (the models of :func:`headline_models`).
    """
    lines = [
        "## Which model explains the study's numbers",
        "",
        (
            "The study publishes E_nominal = 29.771 J, E(Table 5 GA) = 23.7338 J and "
            "E(Table 5 GS) = 23.7268 J but not its armature, damping, mass distribution or spring. "
            "Each family below frees one group of parameters and finds the valid set closest to "
            "ours (weighted distance: masses over 10 %, COMs over 2 cm, armature over 0.5 kg m^2, "
            "damping over 2 N m s/rad, spring over 60 N m) that reproduces the three energies "
            "(docs/identification.md)."
        ),
        "",
        (
            "| model | E nominal (J) | E GA (J) | E GS (J) | residuals nom / GA / GS (J) | "
            "saving GS | S0 share | distance | valid | in ranges | plausible |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    e, sav = ours["energies_J"], ours["saving_percent"]
    lines.append(
        f"| ours | {e['nominal']:.4f} | {e['paper-ga']:.4f} | {e['paper-gs']:.4f} | "
        f"{_fmt_residuals(ours['residuals'])} | {sav['paper-gs']:.2f} % | "
        f"{100 * float(ours['share'][0]):.1f} % | 0 | yes | yes | - |"
    )
    yes = lambda b: "yes" if b else "no"
    for rec in identified:
        e, sav, p = rec["energies_J"], rec["saving_percent"], rec["plausibility"]
        lines.append(
            f"| {rec['family']} | {e['nominal']:.4f} | {e['paper-ga']:.4f} | "
            f"{e['paper-gs']:.4f} | {_fmt_residuals(rec['residuals'])} | "
            f"{sav['paper-gs']:.2f} % | {100 * rec['energy_share']['s0']:.1f} % | "
            f"{rec['distance']:.3f} | {yes(p['valid'])} | {yes(p['within_ranges'])} | "
            f"{yes(rec['plausible'])} |"
        )
    lines += ["", "Study: 29.771 / 23.7338 / 23.7268 J, saving 20.30 % (GS); S0 dominates.", ""]
    plausible = [r for r in identified if r["plausible"]]
    if plausible:
        best = min(plausible, key=lambda r: r["distance"])
        lines.append(
            f"The closest plausible explanation is the family **{best['family']}** "
            f"(distance {best['distance']:.3f})."
        )
    else:
        best = min(identified, key=lambda r: sum(abs(v) for v in r["residuals"].values()))
        lines.append(
            "No family gives a plausible model (fitting all three energies within 0.01 J, "
            f"valid and inside the stated ranges); the closest fit is **{best['family']}**."
        )
    lines += ["", f"Parameters of {best['family']}:", ""]
    lines += _parameter_table(best["parameters"])
    if sensitivity is not None:
        lines += ["", *_sensitivity_lines(sensitivity)]
    if headline is not None:
        lines += ["", *_headline_lines(headline)]
    return lines


def _parameter_table(p: dict[str, Any]) -> list[str]:
    lines = [
        "| joint | mass scale | COM offset (mm) | armature (kg m^2) | damping (N m s/rad) |",
        "|---|---|---|---|---|",
    ]
    for j, name in enumerate(params.JOINT_NAMES):
        off = ", ".join(f"{1e3 * v:+.1f}" for v in p["com_offset_m"][j])
        lines.append(
            f"| {name} | {p['mass_scale'][j]:.4f} | ({off}) | {p['armature_kg_m2'][j]:.4f} | "
            f"{p['damping_N_m_s_rad'][j]:.4f} |"
        )
    k = float(p["spring_stiffness_N_m"])
    lines += ["", f"Spring k = {k:.1f} N/m (moment K_s = {k * _SPRING_LEVER_M2:.2f} N m)."]
    return lines


def sensitivity_ranking(sensitivity: dict[str, Any], result: str, top: int = 5) -> list[tuple]:
    """The ``top`` parameters by total Sobol' index of one result: (name, S_T, S_1, local effect)."""
    sob = sensitivity["sobol"]["results"][result]
    local = sensitivity["local"]
    k = list(local["names"]).index(result)
    effect = np.asarray(local["effect_over_range"])
    order = np.argsort(sob["total"])[::-1][:top]
    return [(sob["names"][i], sob["total"][i], sob["first_order"][i], effect[k, i]) for i in order]


def _sensitivity_lines(sensitivity: dict[str, Any]) -> list[str]:
    sob = sensitivity["sobol"]
    lines = [
        "### How the reported results depend on the model",
        "",
        (
            f"Sobol' indices over the plausible ranges ({sob['n_base']} base rows, "
            f"{sob['n_models']} models) and the local effect (derivative at our model times the "
            "range's width); the five leading parameters of each result by total index:"
        ),
        "",
        "| result | value (ours) | parameter | S_T | S_1 | local effect over range |",
        "|---|---|---|---|---|---|",
    ]
    values = sensitivity["local"]["values"]
    for k, name in enumerate(RESULT_NAMES):
        for rank, (p, st, s1, eff) in enumerate(sensitivity_ranking(sensitivity, name)):
            head = f"{name} | {values[k]:.4f}" if rank == 0 else " | "
            lines.append(f"| {head} | {p} | {st:.3f} | {s1:.3f} | {eff:+.4f} |")
    return lines


def headline_in_model(
    model: ModelParams,
    *,
    budget: int | None = 3000,
    options: dict[str, Any] | None = None,
    seeds: Sequence[int] = (0,),
    presets: Sequence[str] = ("paper-t5",),
    method: str = "cmaes",
    dtype: str = "float64",
    n_samples: int = params.N_SAMPLES,
    sobol_n: int = 64,
    sobol_preset: str = "paper",
    n_bootstrap: int = 20,
) -> dict[str, Any]:
    """The study's headline results re-run in a model (the same ``ArmParams`` every command uses).

    Returns ``table5_J``: E at the nominal and the Table 5 sets and their savings in that model;
    ``runs``: per preset and seed, the optimum of the project's optimizer (``method`` at
    ``budget`` evaluations with the Config overrides ``options``, in ``dtype``), its energy
    re-evaluated in float64, the saving vs the model's own nominal and its coefficients;
    ``sensitivity`` (``sobol_n`` > 0): the Sobol' total-index ranking of the 14 coefficients on
    ``sobol_preset``'s box and the study's claims (S0/S1 lead, B over C) checked on it.
    """
    from baxter_jax.energy import Evaluator
    from baxter_jax.studies.optimization import optimize
    from baxter_jax.studies.sensitivity import run_sensitivity

    arm = parametric.arm_params(model)
    ev = Evaluator(Task(n_samples=n_samples), arm, dtype=dtype)
    ev64 = ev if dtype == "float64" else Evaluator(Task(n_samples=n_samples), arm, dtype="float64")
    B, C = _coefficients(jnp.float64)
    e = np.asarray(ev64.energy(B, C), np.float64)
    table5 = {
        "energy_J": dict(zip(SETS, map(float, e))),
        "saving_percent": {s: float(100 * (e[0] - e[k]) / e[0]) for k, s in enumerate(SETS) if k},
    }
    runs = []
    for preset in presets:
        for seed in seeds:
            best = optimize(
                method,
                preset,
                seed=seed,
                budget=budget,
                options=dict(options or {}),
                evaluator=ev,
                progress=False,
            )
            energy = float(ev64.energy(jnp.asarray(best["B"]), jnp.asarray(best["C"])))
            runs.append(
                {
                    "preset": preset,
                    "seed": seed,
                    "method": method,
                    "best_energy_J": energy,
                    "best_energy_run_dtype_J": best["best_energy_J"],
                    "saving_percent": 100.0 * (e[0] - energy) / e[0],
                    "B": best["B"],
                    "C": best["C"],
                    "feasible_strict": best["feasible_strict"],
                    "evaluations": best["evaluations"],
                }
            )
    out: dict[str, Any] = {
        "table5": table5,
        "runs": runs,
        "budget": budget,
        "options": dict(options or {}),
        "method": method,
        "dtype": dtype,
    }
    if sobol_n > 0:
        result, rec = run_sensitivity(
            "energy", "sobol", sobol_n, preset=sobol_preset, n_bootstrap=n_bootstrap, evaluator=ev
        )
        out["sensitivity"] = {
            "preset": sobol_preset,
            "n_base": sobol_n,
            "names": list(result.names),
            "total": np.asarray(result.total).tolist(),
            "first_order": np.asarray(result.first_order).tolist(),
            "ranking_total": rec["rankings"]["total"],
            "claims_total": rec["claims"]["total"],
        }
    return out


def headline_models(identified: Sequence[Identified | dict[str, Any]]) -> dict[str, ModelParams]:
    """The models whose headline results the report shows: ours, the closest valid fit (smallest
    sum of |energy residuals|; the closest plausible family if one is plausible) and the closest
    fit inside the plausible ranges (when it is another family). A fit that is not
    :func:`plausibility`-valid (a vanishing mass, say) cannot be simulated and is passed over."""
    recs = [r.to_dict() if isinstance(r, Identified) else r for r in identified]
    err = lambda r: sum(abs(v) for v in r["residuals"].values())
    out = {"ours": ModelParams.default()}
    valid = [r for r in recs if r["plausibility"]["valid"]]  # the models MuJoCo can build
    if not valid:
        return out
    best = min([r for r in valid if r["plausible"]] or valid, key=err)
    out[best["family"]] = ModelParams.from_dict(best["parameters"])
    ranged = [r for r in valid if r["plausibility"]["within_ranges"]]
    if ranged:
        closest_in = min(ranged, key=err)
        out[closest_in["family"]] = ModelParams.from_dict(closest_in["parameters"])
    return out


def _headline_lines(headline: dict[str, Any]) -> list[str]:
    """The headline results per model (``{name: headline_in_model(...)}``) as Markdown."""
    first = next(iter(headline.values()))
    lines = [
        "### The study's headline results re-run in the identified models",
        "",
        (
            "Per model: the Table 5 sets' energies and savings against the model's own nominal, "
            f"the optimum of {first['method']} (run in {first['dtype']}, its energy re-evaluated "
            "in float64), and the Sobol' total-index ranking of the 14 coefficients "
            "(the study: S0 and S1 lead, B over C)."
        ),
        "",
        (
            "| model | E nominal (J) | E Table 5 GS (J) | saving Table 5 GS | preset | optimum (J) | "
            "saving of the optimum | evaluations | strict-feasible |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, h in headline.items():
        t = h["table5"]
        head = (
            f"| {name} | {t['energy_J']['nominal']:.4f} | {t['energy_J']['paper-gs']:.4f} | "
            f"{t['saving_percent']['paper-gs']:.2f} %"
        )
        for r in h["runs"]:
            saving = r["saving_percent"]
            saving = "-" if saving is None else f"{saving:.2f} %"
            lines.append(
                f"{head} | {r['preset']} (seed {r['seed']}) | {r['best_energy_J']:.4f} | "
                f"{saving} | {r['evaluations']} | {'yes' if r['feasible_strict'] else 'no'} |"
            )
            head = "|  |  |  | "
        if not h["runs"]:
            lines.append(f"{head} | - | - | - | - | - |")
    with_sens = {n: h["sensitivity"] for n, h in headline.items() if "sensitivity" in h}
    if with_sens:
        s0 = next(iter(with_sens.values()))
        lines += [
            "",
            (
                f"Sobol' total indices of E over the {s0['preset']} box "
                f"({s0['n_base']} base rows), the five leading coefficients:"
            ),
            "",
            "| model | ranking (S_T) | B share | S0, S1 lead | rank of B1 / B2 |",
            "|---|---|---|---|---|",
        ]
        for name, s in with_sens.items():
            total = dict(zip(s["names"], s["total"]))
            top = ", ".join(f"{v} {total[v]:.3f}" for v in s["ranking_total"][:5])
            c = s["claims_total"]
            lines.append(
                f"| {name} | {top} | {100 * c['b_share']:.1f} % | "
                f"{'yes' if c['b1_b2_dominate'] else 'no'} | {c['rank_of_b1']} / {c['rank_of_b2']} |"
            )
    return lines


def identification_study(
    families: Sequence[str] = tuple(FAMILIES),
    *,
    n_samples: int = params.N_SAMPLES,
    n_starts: int = 8,
    n_iterations: int = 60,
    seed: int = 0,
    weights: Weights = Weights(),
    sobol_n: int = 256,
    headline: bool = False,
    headline_budget: int | None = 3000,
    headline_options: dict[str, Any] | None = None,
    headline_dtype: str = "float64",
    headline_presets: Sequence[str] = ("paper-t5",),
    headline_sobol_n: int = 64,
    log=None,
) -> dict[str, Any]:
    """The whole identification, in memory: the families, our model's row, the sensitivity of the
    study's results to the model (``sobol_n`` > 0) and the headline results re-run in the models of
    :func:`headline_models` (``headline``: CMA-ES at ``headline_budget`` evaluations with the
    Config overrides ``headline_options`` in ``headline_dtype``, see :func:`headline_in_model`).
    Returns JSON-ready data with the wall time
    of every part; :func:`write_identification` writes it, :func:`identification_section` shows it.
    """
    import time

    from baxter_jax.util.parallel import run_grouped

    log = log or (lambda text: None)
    timings: dict[str, float] = {}

    def families_part() -> list[dict[str, Any]]:
        t0 = time.perf_counter()
        identified = identify(
            families,
            n_samples=n_samples,
            n_starts=n_starts,
            n_iterations=n_iterations,
            seed=seed,
            weights=weights,
        )
        timings["identify_s"] = time.perf_counter() - t0
        log(f"identify: {len(identified)} families in {timings['identify_s']:.1f} s")
        return [r.to_dict() for r in identified]

    def sensitivity_part() -> dict[str, Any] | None:
        if sobol_n <= 0:
            return None
        t1 = time.perf_counter()
        local = local_sensitivity(n_samples)
        out = {
            "ranges": RANGES,
            "local": {
                k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in local.items()
            },
            "sobol": sobol_sensitivity(sobol_n, seed, n_samples),
        }
        timings["sensitivity_s"] = time.perf_counter() - t1
        log(f"identify: sensitivity to the model in {timings['sensitivity_s']:.1f} s")
        return out

    # Independent parts with programs of their own run side by side (util/parallel.py).
    records, sensitivity = run_grouped(
        [families_part, sensitivity_part], lambda part: part, lambda part: part()
    )
    ours = ours_summary(n_samples)
    results = None
    if headline:
        t2 = time.perf_counter()
        models = list(headline_models(records).items())
        runs = run_grouped(
            models,
            lambda named: named[0],  # each model's evaluator compiles programs of its own
            lambda named: headline_in_model(
                named[1],
                budget=headline_budget,
                options=headline_options,
                dtype=headline_dtype,
                presets=headline_presets,
                seeds=(seed,),
                n_samples=n_samples,
                sobol_n=headline_sobol_n,
            ),
        )
        results = {name: run for (name, _), run in zip(models, runs, strict=True)}
        timings["headline_s"] = time.perf_counter() - t2
        log(f"identify: headline results in {len(results)} models in {timings['headline_s']:.1f} s")
    return {
        "identified": records,
        "ours": {
            "energies_J": ours["energies_J"],
            "residuals": ours["residuals"],
            "share": np.asarray(ours["share"]).tolist(),
            "saving_percent": ours["saving_percent"],
            "projected_gradient_norm_J": ours["projected_gradient_norm_J"],
            "dE_dB_nominal": np.asarray(ours["dE_dB_nominal"]).tolist(),
        },
        "sensitivity": sensitivity,
        "headline": results,
        "config": {
            "families": list(families),
            "n_samples": n_samples,
            "n_starts": n_starts,
            "n_iterations": n_iterations,
            "seed": seed,
            "weights": dataclasses.asdict(weights),
            "sobol_n": sobol_n,
            "headline": headline,
            "headline_budget": headline_budget,
            "headline_options": dict(headline_options or {}),
            "headline_dtype": headline_dtype,
            "headline_presets": list(headline_presets),
            "headline_sobol_n": headline_sobol_n,
        },
        "timings_s": {
            k: timings[k] for k in ("identify_s", "sensitivity_s", "headline_s") if k in timings
        },
    }


def study_section(study: dict[str, Any]) -> list[str]:
    """:func:`identification_section` of an :func:`identification_study` result."""
    return identification_section(
        study["identified"],
        study["ours"],
        sensitivity=study["sensitivity"],
        headline=study["headline"],
    )


def write_identification(folder, study: dict[str, Any], info: dict[str, Any]) -> dict[str, str]:
    """Write an :func:`identification_study` into an (already claimed) folder: identified.json,
    sensitivity.json, headline.json, section.md, energy-shares.png and run.json (the config,
    timings and ``info``: versions, device, command). Returns the files written."""
    from pathlib import Path

    from baxter_jax.util.io import write_json_atomic, write_text_atomic

    folder = Path(folder)
    files = {"identified": "identified.json", "section": "section.md", "plot": "energy-shares.png"}
    write_json_atomic(folder / "identified.json", study["identified"])
    if study["sensitivity"] is not None:
        write_json_atomic(folder / "sensitivity.json", study["sensitivity"])
        files["sensitivity"] = "sensitivity.json"
    if study["headline"] is not None:
        write_json_atomic(folder / "headline.json", study["headline"])
        files["headline"] = "headline.json"
    write_text_atomic(folder / "section.md", "\n".join(study_section(study)) + "\n")
    plot_shares(folder / "energy-shares.png", study["identified"], study["ours"])
    write_json_atomic(
        folder / "run.json",
        {**study["config"], "timings_s": study["timings_s"], "ours": study["ours"], **info},
    )
    files["run"] = "run.json"
    return files


def run_identification(out_dir: str, families: Sequence[str] = tuple(FAMILIES), **kwargs) -> dict:
    """The `baxter-jax identify` run: :func:`identification_study` (``kwargs``) written by
    :func:`write_identification` into a new folder ``out_dir``, claimed before any work.
    Returns the records, the section lines and the folder."""
    from baxter_jax.util.info import run_info
    from baxter_jax.util.io import new_results_dir

    with new_results_dir(out_dir) as claim:
        info = run_info()  # the source revision and command as the run starts
        study = identification_study(families, **kwargs)
        write_identification(claim.path, study, info)
    return {
        "identified": study["identified"],
        "section": study_section(study),
        "dir": str(claim.path),
    }


def plot_shares(path, identified: Sequence[dict[str, Any]], ours: dict[str, Any]):
    """Per-joint share of the nominal energy: ours, each identified family, and the study's claim
    (S0 dominates: the study gives no numbers, so its claim is drawn as a marker on S0)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["ours"] + [r["family"] for r in identified]
    shares = [np.asarray(ours["share"])] + [
        np.array([r["energy_share"][j] for j in params.JOINT_NAMES]) for r in identified
    ]
    x = np.arange(params.N_JOINTS)
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(8, 4))
    for k, (name, share) in enumerate(zip(names, shares)):
        ax.bar(x + (k - (len(names) - 1) / 2) * width, 100 * share, width, label=name)
    ax.annotate(
        "study: S0 dominates",
        (0, 100 * max(s[0] for s in shares)),
        xytext=(0.5, 90),
        arrowprops={"arrowstyle": "->"},
    )
    ax.set_xticks(x, [j.upper() for j in params.JOINT_NAMES])
    ax.set_ylabel("share of the nominal energy (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    ax.set_title("Per-joint energy of the nominal trajectory")
    fig.tight_layout()
    write_figure_atomic(fig, path, dpi=120)
    plt.close(fig)
    return path
