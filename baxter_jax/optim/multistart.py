"""GlobalSearch-style multistart: batched screening, then vmapped projected-BFGS local searches.

1. **Trial points** (``init``): ``n_sobol`` points of a scrambled Sobol sequence
   (``scipy.stats.qmc.Sobol``, seeded from the key; the first ``n_sobol`` points of the next
   power of two) plus ``n_uniform`` uniform draws, all in the box, evaluated in ONE call.
2. **Screening**: the ``n_starts`` best trial points start local searches (``x0``, if given,
   always takes lane 0).
3. **Local searches**, all lanes side by side as one batched computation (``step`` runs a FIXED
   ``iterations_per_step`` iterations; a lane that has stopped is frozen by masks). The method is
   a **projected BFGS** in the scaled variables (Bertsekas-style two-metric projection):

   * binding set ``A = {i: z_i = l_i, g_i > 0} ∪ {i: z_i = u_i, g_i < 0}``; the direction is
     ``p = -M H M g`` with ``M`` the diagonal mask of the free variables and ``H`` the BFGS
     inverse-Hessian approximation. If ``p`` is not a descent direction, or ``H`` is fresh
     (first iteration, after a failed line search), the scaled steepest descent
     ``p = -M g * initial_step * mean(width) / ||M g||_inf`` is used instead;
   * the line search runs along the projection arc ``z(t) = clip(z + t p)``, as one batched
     ``lax.while_loop`` over all lanes that ends when every lane has accepted; a trial point is
     acceptable (Armijo) if ``f(z(t)) <= f(z) + armijo * min(g.(z(t) - z), 0)`` and
     ``f(z(t)) <= f(z)``. ``line_search="armijo"``: backtracking ``t = 1, backtrack, ...``
     (fmincon-like; value-only trials, the gradient at the accepted point);
     ``line_search="wolfe"``: the weak-Wolfe bracketing of Lewis & Overton, "Nonsmooth
     optimization via quasi-Newton methods" (Math. Program. 141, 2013): ``t = 1``; Armijo fails
     -> ``beta = t``; else the slope along the arc ``phi'(t) < wolfe * phi'(0)`` -> ``alpha = t``;
     else accept; next ``t = (alpha + beta) / 2`` once ``beta`` is finite, else ``2 alpha``
     (every trial evaluates the objective, and its gradient where Armijo holds; after
     ``max_line_search`` trials the last Armijo point ``alpha`` is taken if there is one).
     The Wolfe condition makes steps cross the kinks of an exact penalty, so that BFGS learns
     their curvature: it is the line search for nonsmooth objectives such as ``strict``;
   * BFGS update of ``H = J J^T`` in product form (Brodlie, Gourlay & Greenstadt, IMA J. Appl.
     Math. 11, 1973): ``J_new = R^T`` from the QR factorization of
     ``[(I - rho s y^T) J, sqrt(rho) s]^T``, ``rho = 1 / s.y``, with ``s = z_new - z``,
     ``y = g_new - g``, when ``s.y > 1e-10 |s| |y|`` (else skipped); a fresh ``H`` is first set
     to ``(s.y / y.y) I``. The factored form keeps ``H`` positive definite in float32 when
     the kinks of a penalty make it very ill-conditioned (the plain update then loses
     definiteness);
   * a failed line search (no Armijo point) resets ``H`` (steepest descent next); a failure
     with a fresh ``H`` stops the lane.

   Gradients: exact (``problem.value_and_grad``, else ``jax`` autodiff of ``sum(fun)``), or
   forward finite differences with fmincon's step ``delta_i = h * sign'(z_i) * max(|z_i|, 1)``
   on the scaled variables (``sign'(0) = 1``; the step is reversed where ``z + delta`` would
   leave the box, like fmincon's bound-honouring differences), ``h = fd_step`` or
   ``sqrt(eps)`` (1.49e-8 in float64). A finite-difference gradient costs ``d`` evaluations.

   Per-lane stopping (fmincon-like, scaled variables, infinity norms): projected gradient
   ``||clip(z - g) - z||_inf <= gtol``; step ``||s||_inf <= step_tolerance (1 + ||z||_inf)``;
   function change ``|f_old - f_new| <= function_tolerance (1 + |f_old|)``; ``max_iterations``;
   line-search failure.
4. **Relaxation first** (``relaxed_fraction > 0`` and a problem with a ``relaxation``, e.g. the
   ``strict`` preset's energy without its penalty): a two-stage penalty continuation (the
   sequential penalty method of Fiacco & McCormick with the weights 0 and the problem's own).
   The trial points are screened and the lanes run on the relaxation until every lane has
   stopped, at the latest after ``relaxed_fraction * max_iterations`` iterations; then every
   lane restarts (fresh ``H``) on the problem itself from its end point, until
   ``max_iterations`` iterations in all. Under an exact penalty the feasible region near the
   relaxation's minima (e.g. the arrival-limited strip beside the slow box corner) is a narrow
   basin that starts from the box rarely reach; from the relaxed minima it is the nearest one.
5. **Result**: the best lane, every lane's end point, and the distinct local minima (lanes whose
   end points agree within ``dedup_tol * width`` in every scaled coordinate are merged), sorted.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import qmc

from .base import (
    BoxProblem,
    ConfigBase,
    Result,
    as_raw_key,
    build,
    check_choice,
    check_range,
    evaluate_scaled,
    finite_mean,
    problem_jit,
    pytree_dataclass,
    split_config,
)

__all__ = [
    "Config",
    "LocalMinimum",
    "MultistartResult",
    "State",
    "fd_gradient",
    "fd_steps",
    "init",
    "make",
    "metrics",
    "name",
    "result",
    "run_block",
    "run_lanes_block",
    "step",
]

RUNNING, GTOL, XTOL, FTOL, MAX_ITERATIONS, LINE_SEARCH, NONFINITE = range(7)
LANE_REASONS = {
    RUNNING: "running",
    GTOL: "projected gradient <= gtol",
    XTOL: "relative step <= step_tolerance",
    FTOL: "relative function change <= function_tolerance",
    MAX_ITERATIONS: "maximum number of iterations reached",
    LINE_SEARCH: "line search failed along steepest descent",
    NONFINITE: "non-finite objective at the start point",
}
CONVERGED = (GTOL, XTOL, FTOL)
LINE_SEARCHES = ("armijo", "wolfe")
# Hyperparameters passed to the jitted step as traced values (changing them does not recompile).
DYNAMIC = (
    "fd_step",
    "max_iterations",
    "gtol",
    "step_tolerance",
    "function_tolerance",
    "armijo",
    "wolfe",
    "backtrack",
    "max_line_search",
    "initial_step",
    "relaxed_fraction",
)


@dataclasses.dataclass(frozen=True)
class Config(ConfigBase):
    """Multistart hyperparameters (tolerances like fmincon's, 1e-6; old names in ``ALIASES``).

    Attributes:
        n_starts: local searches run side by side.
        n_sobol: scrambled Sobol trial points.
        n_uniform: uniform random trial points.
        x0: optional start point in ORIGINAL variables (always lane 0).
        gradient: "exact" (value_and_grad or autodiff) or "forward" (finite differences).
        fd_step: relative finite-difference step h; ``None`` = sqrt(machine epsilon).
        max_iterations: iterations per lane (both stages, with a relaxation).
        iterations_per_step: fixed iterations done by one ``step``.
        gtol: projected-gradient tolerance (fmincon OptimalityTolerance), scaled variables.
        step_tolerance: relative step tolerance (fmincon StepTolerance).
        function_tolerance: relative function-change tolerance (fmincon FunctionTolerance).
        line_search: "armijo" (backtracking) or "wolfe" (Lewis-Overton bracketing).
        armijo: sufficient-decrease constant in (0, 1).
        wolfe: curvature constant of the Wolfe condition, in (armijo, 1).
        backtrack: step reduction factor of the Armijo backtracking, in (0, 1).
        max_line_search: trials per line search.
        initial_step: steepest-descent trial step, fraction of the mean box width.
        dedup_tol: minima closer than this fraction of the box width (every coordinate) merge.
        relaxed_fraction: on a problem with a ``relaxation``, the share of ``max_iterations``
            available to the relaxation stage, in [0, 1); 0 skips it.
    """

    n_starts: int = 32
    n_sobol: int = 512
    n_uniform: int = 512
    x0: tuple[float, ...] | None = None
    gradient: str = "exact"
    fd_step: float | None = None
    max_iterations: int = 200
    iterations_per_step: int = 10
    gtol: float = 1e-6
    step_tolerance: float = 1e-6
    function_tolerance: float = 1e-6
    line_search: str = "armijo"
    armijo: float = 1e-4
    wolfe: float = 0.5
    backtrack: float = 0.5
    max_line_search: int = 30
    initial_step: float = 0.1
    dedup_tol: float = 1e-3
    relaxed_fraction: float = 0.0

    ALIASES: ClassVar[dict[str, str]] = {
        "xtol": "step_tolerance",
        "ftol": "function_tolerance",
    }

    def __post_init__(self) -> None:
        check_range("n_starts", self.n_starts, 1, None, integer=True)
        check_range("n_sobol", self.n_sobol, 0, None, integer=True)
        check_range("n_uniform", self.n_uniform, 0, None, integer=True)
        n_trial = self.n_sobol + self.n_uniform + (self.x0 is not None)
        if n_trial < self.n_starts:
            raise ValueError(
                f"n_sobol + n_uniform (+1 with x0) = {n_trial} trial points must be >= "
                f"n_starts ({self.n_starts})"
            )
        if self.x0 is not None:
            x0 = tuple(float(v) for v in np.asarray(self.x0, dtype=np.float64).reshape(-1))
            object.__setattr__(self, "x0", x0)
        check_choice("gradient", self.gradient, ("exact", "forward"))
        if self.fd_step is not None:
            check_range("fd_step", self.fd_step, 0.0, 1.0, low_open=True)
        check_range("max_iterations", self.max_iterations, 1, None, integer=True)
        check_range("iterations_per_step", self.iterations_per_step, 1, None, integer=True)
        check_range("gtol", self.gtol, 0.0, None)
        check_range("step_tolerance", self.step_tolerance, 0.0, None)
        check_range("function_tolerance", self.function_tolerance, 0.0, None)
        check_choice("line_search", self.line_search, LINE_SEARCHES)
        check_range("armijo", self.armijo, 0.0, 1.0, low_open=True, high_open=True)
        check_range("wolfe", self.wolfe, self.armijo, 1.0, low_open=True, high_open=True)
        check_range("backtrack", self.backtrack, 0.0, 1.0, low_open=True, high_open=True)
        check_range("max_line_search", self.max_line_search, 1, None, integer=True)
        check_range("initial_step", self.initial_step, 0.0, None, low_open=True)
        check_range("dedup_tol", self.dedup_tol, 0.0, None)
        check_range("relaxed_fraction", self.relaxed_fraction, 0.0, 1.0, high_open=True)


@pytree_dataclass
class State:
    """Multistart state: n lanes of local searches (a pytree of arrays, scaled variables).

    Attributes:
        x: (n, d) current points; f: (n,) values; g: (n, d) gradients (scaled variables), of
            the relaxation while ``phase`` is 0.
        inv_hessian_factor: (n, d, d) factors J of the BFGS inverse-Hessian approximations
            ``H = J J^T``.
        fresh: (n,) bool, ``H`` not yet initialised (steepest descent next).
        iterations, lane_fev, lane_gev: (n,) int32 per-lane iteration/evaluation counts
            (``lane_fev`` includes line-search trials and finite-difference points).
        lane_stop: (n,) int32 per-lane stop code (see ``LANE_REASONS``).
        x_start: (n, d), f_start: (n,) the screened start points and values.
        n_fev_trial: () int32 trial-point evaluations.
        steps: () int32 ``step`` calls done; clock: () int32 iterations done by the batch.
        phase: () int32, 0 on the problem's relaxation, 1 on the problem itself.
        stop_code: () int32, 1 once every lane stopped on the problem itself.
    """

    x: jax.Array
    f: jax.Array
    g: jax.Array
    inv_hessian_factor: jax.Array
    fresh: jax.Array
    iterations: jax.Array
    lane_fev: jax.Array
    lane_gev: jax.Array
    lane_stop: jax.Array
    x_start: jax.Array
    f_start: jax.Array
    n_fev_trial: jax.Array
    steps: jax.Array
    clock: jax.Array
    phase: jax.Array
    stop_code: jax.Array


@dataclasses.dataclass(frozen=True)
class LocalMinimum:
    """A distinct end point of the local searches.

    Attributes:
        x: (d,) ORIGINAL variables (the best lane of the cluster); fun: its value.
        lanes: lanes that ended there; converged: whether any of them met a tolerance.
    """

    x: np.ndarray
    fun: float
    lanes: tuple[int, ...]
    converged: bool


@dataclasses.dataclass(frozen=True)
class MultistartResult(Result):
    """:class:`Result` plus per-lane details and the distinct local minima (sorted by value).

    Attributes:
        minima: distinct minima, best first.
        lane_x: (n, d) end points (original variables); lane_fun: (n,) values.
        lane_iterations, lane_fev, lane_gev: (n,) per-lane counts; lane_reason: per-lane reason.
        x_start: (n, d) start points (original variables); f_start: (n,) start values (of the
            relaxation, if the lanes started on it).
        n_fev_trial: evaluations spent on the trial points.
    """

    minima: tuple[LocalMinimum, ...]
    lane_x: np.ndarray
    lane_fun: np.ndarray
    lane_iterations: np.ndarray
    lane_fev: np.ndarray
    lane_gev: np.ndarray
    lane_reason: tuple[str, ...]
    x_start: np.ndarray
    f_start: np.ndarray
    n_fev_trial: int


def fd_steps(z: jax.Array, h: float, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """fmincon's forward-difference steps ``h * sign'(z) * max(|z|, 1)``, reversed at the box.

    Shapes: z (..., d) scaled variables, bounds (d,); returns (..., d).
    """
    delta = h * jnp.where(z >= 0, 1.0, -1.0) * jnp.maximum(jnp.abs(z), 1.0)
    outside = (z + delta > upper) | (z + delta < lower)
    return jnp.where(outside, -delta, delta)


def _default_h(dtype: Any) -> float:
    return float(math.sqrt(jnp.finfo(dtype).eps))


def fd_gradient(
    problem: BoxProblem, z: jax.Array, f: jax.Array, h: float | jax.Array | None = None
) -> jax.Array:
    """Forward-difference gradient (n, d) at scaled points z (n, d) with values f (n,).

    Uses d extra evaluations per point, all in one batched call of ``problem.fun``.
    """
    lower, upper = problem.scaled_bounds()
    h = _default_h(z.dtype) if h is None else h
    n, d = z.shape
    delta = fd_steps(z, h, lower, upper)
    points = z[:, None, :] + jnp.eye(d, dtype=z.dtype)[None] * delta[:, :, None]
    f_plus = problem.eval_scaled(points.reshape(n * d, d)).reshape(n, d)
    g = (f_plus - f[:, None]) / delta
    return jnp.where(jnp.isfinite(g), g, 0.0)


def _gradient(
    problem: BoxProblem, config: Config, hyper: dict[str, jax.Array], z: jax.Array, f: jax.Array
) -> tuple[jax.Array, int]:
    """Gradient at scaled points with values f, and its cost in objective evaluations per point."""
    if config.gradient == "forward":
        return fd_gradient(problem, z, f, hyper["fd_step"]), problem.dim
    return problem.value_and_grad_scaled(z)[1], 0


def _value_and_gradient(
    problem: BoxProblem, config: Config, hyper: dict[str, jax.Array], z: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Objective and gradient at scaled points z (n, d) (NaN values as +inf)."""
    if config.gradient == "forward":
        f = problem.eval_scaled(z)
        return f, fd_gradient(problem, z, f, hyper["fd_step"])
    return problem.value_and_grad_scaled(z)


def _projected_gradient_norm(z: jax.Array, g: jax.Array, lower: jax.Array, upper: jax.Array):
    return jnp.max(jnp.abs(jnp.clip(z - g, lower, upper) - z), axis=-1)


def _split(config: Config, problem: BoxProblem) -> tuple[Config, dict[str, jax.Array]]:
    if config.fd_step is None:
        config = dataclasses.replace(config, fd_step=_default_h(problem.float_dtype))
    return split_config(config, DYNAMIC, problem.float_dtype)


def _relaxes(problem: BoxProblem, config: Config) -> bool:
    """Whether the lanes start on ``problem.relaxation``."""
    return problem.relaxation is not None and config.relaxed_fraction > 0


def _start_lanes(
    x: jax.Array,
    f: jax.Array,
    g: jax.Array,
    hyper: dict[str, jax.Array],
    lower: jax.Array,
    upper: jax.Array,
) -> dict[str, jax.Array]:
    """The State fields of lanes (re)starting at x with values f and gradients g: fresh H."""
    n, d = x.shape
    pg = _projected_gradient_norm(x, g, lower, upper)
    stop = jnp.where(~jnp.isfinite(f), NONFINITE, jnp.where(pg <= hyper["gtol"], GTOL, RUNNING))
    return {
        "x": x,
        "f": f,
        "g": g,
        "inv_hessian_factor": jnp.broadcast_to(jnp.eye(d, dtype=x.dtype), (n, d, d)),
        "fresh": jnp.ones((n,), bool),
        "lane_stop": stop.astype(jnp.int32),
    }


@problem_jit
def _start(
    x: jax.Array, f: jax.Array, hyper: dict[str, jax.Array], problem: BoxProblem, config: Config
) -> tuple[dict[str, jax.Array], int]:
    g, fev = _gradient(problem, config, hyper, x, f)
    return _start_lanes(x, f, g, hyper, *problem.scaled_bounds()), fev


def init(key: jax.Array, problem: BoxProblem, config: Config | None = None) -> State:
    """Trial points (Sobol + uniform), one batched evaluation, screening, start gradients.

    With a relaxation stage the trial points are evaluated and screened on the relaxation.
    """
    config = config or Config()
    key = as_raw_key(key)
    lower, upper = problem.scaled_bounds()
    dt, d = lower.dtype, problem.dim
    target = problem.relaxation if _relaxes(problem, config) else problem
    rng = np.random.default_rng(np.random.SeedSequence(np.asarray(key).tolist()))
    parts = []
    if config.n_sobol:
        m = math.ceil(math.log2(config.n_sobol))
        sobol = qmc.Sobol(d, scramble=True, seed=rng).random_base2(m)[: config.n_sobol]
        parts.append(jnp.asarray(sobol, dt))
    if config.n_uniform:
        parts.append(jax.random.uniform(key, (config.n_uniform, d), dt))
    unit = jnp.concatenate(parts, axis=0) if parts else jnp.zeros((0, d), dt)
    trial = lower + unit * (upper - lower)
    n_keep = config.n_starts
    if config.x0 is not None:
        x0 = np.asarray(config.x0)
        if x0.shape != (d,) or np.any(x0 < problem.lower) or np.any(x0 > problem.upper):
            raise ValueError(f"x0 must be {d} values inside [lower, upper], got {list(config.x0)}")
        trial = jnp.concatenate([problem.to_scaled(jnp.asarray(x0, dt))[None], trial], axis=0)
    f_trial = evaluate_scaled(trial, target)
    if config.x0 is not None:
        rest = 1 + jnp.argsort(f_trial[1:], stable=True)[: n_keep - 1]
        chosen = jnp.concatenate([jnp.zeros((1,), rest.dtype), rest])
    else:
        chosen = jnp.argsort(f_trial, stable=True)[:n_keep]
    x, f = trial[chosen], f_trial[chosen]
    static, hyper = _split(config, problem)
    lanes, fev = _start(x, f, hyper, problem=target, config=static)
    n = x.shape[0]
    return State(
        **lanes,
        iterations=jnp.zeros((n,), jnp.int32),
        lane_fev=jnp.full((n,), fev, jnp.int32),
        lane_gev=jnp.ones((n,), jnp.int32),
        x_start=x,
        f_start=f,
        n_fev_trial=jnp.int32(trial.shape[0]),
        steps=jnp.int32(0),
        clock=jnp.int32(0),
        phase=jnp.int32(0 if target is not problem else 1),
        stop_code=jnp.int32(0),
    )


def _armijo_search(
    problem: BoxProblem,
    config: Config,
    hyper: dict[str, jax.Array],
    x: jax.Array,
    f: jax.Array,
    g: jax.Array,
    p: jax.Array,
    active: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Batched projected Armijo backtracking, then the gradient at the accepted points.

    Returns (x_new, f_new, g_new, accepted, objective evaluations, gradients) per lane.
    """
    lower, upper = problem.scaled_bounds()

    def cond(carry):
        k, searching = carry[0], carry[1]
        return (k < hyper["max_line_search"]) & jnp.any(searching)

    def body(carry):
        k, searching, alpha, x_acc, f_acc, trials = carry
        z = jnp.clip(x + alpha[:, None] * p, lower, upper)
        fz = problem.eval_scaled(z)
        slope = jnp.minimum(jnp.sum(g * (z - x), axis=1), 0.0)
        ok = jnp.isfinite(fz) & (fz <= f + hyper["armijo"] * slope) & (fz <= f)
        take = searching & ok
        x_acc = jnp.where(take[:, None], z, x_acc)
        f_acc = jnp.where(take, fz, f_acc)
        trials = trials + searching.astype(jnp.int32)
        searching = searching & ~ok
        alpha = jnp.where(searching, alpha * hyper["backtrack"], alpha)
        return k + 1, searching, alpha, x_acc, f_acc, trials

    n = x.shape[0]
    carry = (jnp.int32(0), active, jnp.ones((n,), x.dtype), x, f, jnp.zeros((n,), jnp.int32))
    _, searching, _, x_new, f_new, trials = jax.lax.while_loop(cond, body, carry)
    accepted = active & ~searching
    g_new, fd_cost = _gradient(problem, config, hyper, x_new, f_new)
    g_new = jnp.where(accepted[:, None], g_new, g)
    gev = accepted.astype(jnp.int32)
    return x_new, f_new, g_new, accepted, trials + fd_cost * gev, gev


def _wolfe_search(
    problem: BoxProblem,
    config: Config,
    hyper: dict[str, jax.Array],
    x: jax.Array,
    f: jax.Array,
    g: jax.Array,
    p: jax.Array,
    active: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Batched weak-Wolfe bracketing (Lewis & Overton 2013) along the projection arc.

    The slope of ``phi(t) = f(clip(z + t p))`` counts only the coordinates that the projection
    does not stop. A trial's gradient is computed only where its Armijo test holds (the Wolfe
    test needs it; a trial that fails Armijo only shrinks the bracket). Returns (x_new, f_new,
    g_new, accepted, objective evaluations, gradients) per lane.
    """
    lower, upper = problem.scaled_bounds()
    pushed = ((x <= lower) & (p < 0)) | ((x >= upper) & (p > 0))
    slope0 = jnp.sum(jnp.where(pushed, 0.0, g * p), axis=1)
    fd_cost = problem.dim if config.gradient == "forward" else 0

    def cond(carry):
        k, searching = carry[0], carry[1]
        return (k < hyper["max_line_search"]) & jnp.any(searching)

    def body(carry):
        k, searching, t, lo, hi, x_acc, f_acc, g_acc, found, fev, gev = carry
        raw = x + t[:, None] * p
        z = jnp.clip(raw, lower, upper)
        fz = problem.eval_scaled(z)
        decrease = jnp.minimum(jnp.sum(g * (z - x), axis=1), 0.0)
        armijo = jnp.isfinite(fz) & (fz <= f + hyper["armijo"] * decrease) & (fz <= f)
        take = searching & armijo
        gz = jax.lax.cond(
            jnp.any(take),
            lambda: _gradient(problem, config, hyper, z, fz)[0],
            lambda: jnp.zeros_like(z),
        )
        moving = (raw > lower) & (raw < upper)
        wolfe = jnp.sum(jnp.where(moving, gz * p, 0.0), axis=1) >= hyper["wolfe"] * slope0
        x_acc = jnp.where(take[:, None], z, x_acc)
        f_acc = jnp.where(take, fz, f_acc)
        g_acc = jnp.where(take[:, None], gz, g_acc)
        fev = fev + searching.astype(jnp.int32) + fd_cost * take.astype(jnp.int32)
        gev = gev + take.astype(jnp.int32)
        hi = jnp.where(searching & ~armijo, t, hi)
        lo = jnp.where(take & ~wolfe, t, lo)
        searching = searching & ~(armijo & wolfe)
        t = jnp.where(searching, jnp.where(jnp.isfinite(hi), 0.5 * (lo + hi), 2.0 * lo), t)
        return k + 1, searching, t, lo, hi, x_acc, f_acc, g_acc, found | take, fev, gev

    n, dt = x.shape[0], x.dtype
    zeros = jnp.zeros((n,), jnp.int32)
    carry = (
        jnp.int32(0),
        active,
        jnp.ones((n,), dt),
        jnp.zeros((n,), dt),
        jnp.full((n,), jnp.inf, dt),
        x,
        f,
        g,
        jnp.zeros((n,), bool),
        zeros,
        zeros,
    )
    x_new, f_new, g_new, found, fev, gev = jax.lax.while_loop(cond, body, carry)[5:]
    return x_new, f_new, g_new, active & found, fev, gev


def _bfgs_update(
    factor: jax.Array, fresh: jax.Array, s: jax.Array, y: jax.Array, ok: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Product-form BFGS update of ``H = J J^T``: (J_new, updated) per lane (see the module doc)."""
    d = s.shape[1]
    sy, yy = jnp.sum(s * y, axis=1), jnp.sum(y * y, axis=1)
    curvature = ok & (sy > 1e-10 * jnp.sqrt(jnp.sum(s * s, axis=1) * yy))
    safe_sy = jnp.where(curvature, sy, 1.0)
    gamma = jnp.sqrt(safe_sy / jnp.where(curvature, yy, 1.0))
    base = jnp.where(fresh[:, None, None], gamma[:, None, None] * jnp.eye(d, dtype=s.dtype), factor)
    rho = 1.0 / safe_sy
    left = base - rho[:, None, None] * s[:, :, None] * jnp.einsum("ni,nij->nj", y, base)[:, None]
    wide = jnp.concatenate([left, (jnp.sqrt(rho)[:, None] * s)[:, :, None]], axis=2)
    r = jnp.linalg.qr(jnp.swapaxes(wide, 1, 2), mode="r")
    return jnp.where(curvature[:, None, None], jnp.swapaxes(r, 1, 2), factor), curvature


def _iteration(
    state: State,
    hyper: dict[str, jax.Array],
    problem: BoxProblem,
    config: Config,
    limit: jax.Array,
) -> State:
    """One projected-BFGS iteration of every running lane on ``problem`` (stopped lanes frozen).

    ``limit``: the clock value at which running lanes stop with MAX_ITERATIONS.
    """
    lower, upper = problem.scaled_bounds()
    dt = lower.dtype
    active = state.lane_stop == RUNNING
    x, f, g, factor = state.x, state.f, state.g, state.inv_hessian_factor

    binding = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
    free = (~binding).astype(dt)
    mg = free * g
    sd_scale = (
        hyper["initial_step"]
        * jnp.mean(upper - lower)
        / jnp.maximum(jnp.max(jnp.abs(mg), axis=1), jnp.finfo(dt).tiny)
    )
    p_qn = -free * jnp.einsum("nij,nj->ni", factor, jnp.einsum("nji,nj->ni", factor, mg))
    use_sd = state.fresh | ~(jnp.sum(g * p_qn, axis=1) < 0)
    p = jnp.where(use_sd[:, None], -mg * sd_scale[:, None], p_qn)

    search = _wolfe_search if config.line_search == "wolfe" else _armijo_search
    x_new, f_new, g_new, accepted, fev, gev = search(problem, config, hyper, x, f, g, p, active)
    s = x_new - x
    factor_new, curvature = _bfgs_update(factor, state.fresh, s, g_new - g, accepted)
    failed = active & ~accepted
    fresh = jnp.where(curvature, False, state.fresh | failed)

    pg = _projected_gradient_norm(x_new, g_new, lower, upper)
    x_norm = jnp.max(jnp.abs(x_new), axis=1)
    stop = jnp.select(
        [
            failed & state.fresh,
            accepted & (pg <= hyper["gtol"]),
            accepted & (jnp.max(jnp.abs(s), axis=1) <= hyper["step_tolerance"] * (1 + x_norm)),
            accepted & (jnp.abs(f - f_new) <= hyper["function_tolerance"] * (1 + jnp.abs(f))),
            jnp.broadcast_to(state.clock + 1 >= limit, active.shape),
        ],
        [LINE_SEARCH, GTOL, XTOL, FTOL, MAX_ITERATIONS],
        RUNNING,
    ).astype(jnp.int32)

    def keep(new, old):
        mask = active.reshape((-1,) + (1,) * (new.ndim - 1))
        return jnp.where(mask, new, old)

    return state.replace(
        x=keep(x_new, x),
        f=keep(f_new, f),
        g=keep(g_new, g),
        inv_hessian_factor=keep(factor_new, factor),
        fresh=keep(fresh, state.fresh),
        iterations=state.iterations + active.astype(jnp.int32),
        lane_fev=state.lane_fev + fev,
        lane_gev=state.lane_gev + gev,
        lane_stop=keep(stop, state.lane_stop),
        clock=state.clock + 1,
    )


def _block(
    state: State,
    hyper: dict[str, jax.Array],
    problem: BoxProblem,
    config: Config,
    relaxed: bool | jax.Array,
) -> State:
    """``iterations_per_step`` iterations on the problem or (``relaxed``) on its relaxation.

    At the end of the relaxation stage (every lane stopped, or its share of the iterations
    spent) every lane restarts on the problem itself from its end point. ``relaxed`` is a
    Python bool (one stage per program, under :func:`~baxter_jax.optim.base.by_phase`), or a
    traced bool on a problem with staged functions (both stages in one program, one copy of the
    objective's iteration).
    """
    relaxed_limit = jnp.floor(hyper["relaxed_fraction"] * hyper["max_iterations"]).astype(jnp.int32)
    if isinstance(relaxed, bool):
        limit = relaxed_limit if relaxed else hyper["max_iterations"]
        target = problem.relaxation if relaxed else problem
    else:
        limit = jnp.where(relaxed, relaxed_limit, hyper["max_iterations"])
        target = problem.at_stage(relaxed)
    state = jax.lax.scan(
        lambda s, _: (_iteration(s, hyper, target, config, jnp.maximum(limit, 1)), None),
        state,
        None,
        length=config.iterations_per_step,
    )[0]
    lanes_done = jnp.all(state.lane_stop != RUNNING)
    state = state.replace(steps=state.steps + 1)
    if relaxed is False:
        return state.replace(stop_code=lanes_done.astype(jnp.int32))

    def restart(s: State) -> State:
        f, g = _value_and_gradient(problem, config, hyper, s.x)
        lanes = _start_lanes(s.x, f, g, hyper, *problem.scaled_bounds())
        fd_cost = problem.dim if config.gradient == "forward" else 0
        return s.replace(
            **lanes,
            lane_fev=s.lane_fev + 1 + fd_cost,
            lane_gev=s.lane_gev + 1,
            phase=jnp.int32(1),
        )

    if relaxed is True:
        return jax.lax.cond(lanes_done, restart, lambda s: s, state)
    stop = jnp.where(relaxed, state.stop_code, lanes_done.astype(jnp.int32))
    return jax.lax.cond(relaxed & lanes_done, restart, lambda s: s, state.replace(stop_code=stop))


def _metrics(state: State) -> dict[str, jax.Array]:
    """History fields: best_f and mean_f over lanes (+inf on the relaxation), n_fev, n_gev, ..."""
    on_problem = state.phase == 1
    return {
        "best_f": jnp.where(on_problem, jnp.min(state.f), jnp.inf),
        "mean_f": jnp.where(on_problem, finite_mean(state.f), jnp.inf),
        "n_fev": state.n_fev_trial + jnp.sum(state.lane_fev),
        "n_gev": jnp.sum(state.lane_gev),
        "stopped": state.stop_code != 0,
    }


def distinct_minima(
    z: np.ndarray, f: np.ndarray, width: np.ndarray, tol: float
) -> list[tuple[int, list[int]]]:
    """Greedy clustering of lane end points: (representative lane, member lanes), best first.

    Shapes: z (n, d) scaled, f (n,), width (d,); ``tol`` a fraction of the width. Lanes with
    non-finite f are skipped.
    """
    clusters: list[tuple[int, list[int]]] = []
    for i in np.argsort(f, kind="stable"):
        if not np.isfinite(f[i]):
            continue
        for rep, members in clusters:
            if np.all(np.abs(z[i] - z[rep]) <= tol * width):
                members.append(int(i))
                break
        else:
            clusters.append((int(i), [int(i)]))
    return clusters


def result(state: State, problem: BoxProblem, config: Config | None = None) -> MultistartResult:
    """Best lane, per-lane details and the distinct local minima (original variables).

    While the lanes are still on the relaxation, ``fun`` and ``lane_fun`` are +inf, ``minima``
    is empty and ``x`` is the lane with the best relaxed value.
    """
    config = config or Config()
    z = np.asarray(state.x)
    f = np.asarray(state.f)
    codes = np.asarray(state.lane_stop)
    relaxed = int(state.phase) == 0
    best = int(np.argmin(f))
    if relaxed:
        f = np.full_like(f, np.inf)
    x = problem.box_points(state.x)
    lower, upper = (np.asarray(b) for b in problem.scaled_bounds())
    minima = tuple(
        LocalMinimum(
            x=x[rep],
            fun=float(f[rep]),
            lanes=tuple(members),
            converged=bool(np.isin(codes[members], CONVERGED).any()),
        )
        for rep, members in distinct_minima(z, f, upper - lower, config.dedup_tol)
    )
    stopped = bool(state.stop_code)
    reason = "all local searches stopped" if stopped else "running"
    lane_fev = np.asarray(state.lane_fev)
    return MultistartResult(
        x=x[best],
        fun=float(f[best]),
        n_fev=int(state.n_fev_trial) + int(lane_fev.sum()),
        n_gev=int(np.asarray(state.lane_gev).sum()),
        n_steps=int(np.asarray(state.iterations).max()),
        stopped=stopped,
        reason=reason + (" (on the relaxation)" if relaxed else ""),
        minima=minima,
        lane_x=x,
        lane_fun=f,
        lane_iterations=np.asarray(state.iterations),
        lane_fev=lane_fev,
        lane_gev=np.asarray(state.lane_gev),
        lane_reason=tuple(LANE_REASONS[int(c)] for c in codes),
        x_start=np.asarray(problem.to_original(state.x_start)),
        f_start=np.asarray(state.f_start),
        n_fev_trial=int(state.n_fev_trial),
    )


_METHOD = build(
    "multistart",
    Config,
    init=init,
    result=result,
    metrics=_metrics,
    dynamic=DYNAMIC,
    advance=_block,
    two_stage=True,
    traced_phase=True,
    split=_split,
)
name = _METHOD.name
step, metrics, make = _METHOD.step, _METHOD.metrics, _METHOD.make
run_block, run_lanes_block = _METHOD.run_block, _METHOD.run_lanes_block
