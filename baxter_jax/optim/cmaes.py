"""CMA-ES on the scaled variables, with bounds handled by a smooth box transformation.

The update is the (mu/mu_w, lambda)-CMA-ES of Hansen, "The CMA Evolution Strategy: A Tutorial"
(arXiv:1604.00772, 2016), with its default constants: recombination weights
``w_i ∝ ln((lambda+1)/2) - ln i`` for the ``mu = lambda // 2`` best (positive weights only; the
tutorial's optional negative "active" weights are not used), ``c_sigma = (mu_eff+2)/(d+mu_eff+5)``,
``d_sigma = 1 + 2 max(0, sqrt((mu_eff-1)/(d+1)) - 1) + c_sigma``,
``c_c = (4+mu_eff/d)/(d+4+2 mu_eff/d)``, ``c_1 = 2/((d+1.3)^2+mu_eff)``,
``c_mu = min(1-c_1, 2 (mu_eff-2+1/mu_eff)/((d+2)^2+mu_eff))``, the ``h_sigma`` stall of the
rank-one update, and an eigendecomposition of C every generation.

Bounds: CMA-ES samples an unbounded "genotype" ``x`` and evaluates ``f(T(x))``, where ``T`` is
the linear-quadratic box transformation of Hansen's ``cma`` package
(``BoxConstraintsLinQuadTransformation``), coordinate by coordinate: identity on
``[l + a_l, u - a_u]``, ``T(x) = l + (x - l + a_l)^2 / (4 a_l)`` below (and
``u - (x - u - a_u)^2 / (4 a_u)`` above), continued by mirroring at ``l - a_l`` and ``u + a_u``,
with ``a_l = min(width/2, (1 + |l|)/20)`` (likewise ``a_u``). ``T`` is C1, maps onto the box and
has zero slope at the pre-image of a bound, so an optimum on a bound becomes a smooth minimum of
``f(T(x))`` and CMA-ES converges to it at its usual linear rate (plain mirroring or clipping make
it a kink and converge much more slowly). Every evaluated point ``T(x)`` is feasible; the best
point and the reported solution are evaluated points.

Initial distribution: mean = box centre (or ``x0``), ``sigma = sigma0 * mean(width)`` and
``C = diag((width / mean(width))**2)``, i.e. per-coordinate standard deviations
``sigma0 * width_i`` in scaled variables. Stopping (Hansen's ``cma`` names): ``tolfun`` (range of
the current values and of the best values of the last ``10 + ceil(30 d / lambda)`` generations
below ``function_tolerance``), ``tolx`` (``sigma * max(sqrt(diag C), |p_c|) <
step_tolerance``, scaled variables), ``conditioncov`` (condition number of C above
``condition_limit``), non-finite state, or ``max_generations``.

Relaxation first (``relaxed_fraction > 0`` and a problem with a ``relaxation``, e.g. the
``strict`` preset's energy without its penalty): a two-stage penalty continuation (the
sequential penalty method of Fiacco & McCormick with the weights 0 and the problem's own). The
run starts on the relaxation; when one of the stopping criteria above fires there, at the latest
after ``relaxed_fraction * max_generations`` generations, it restarts on the problem itself with
a fresh distribution (``sigma0 = restart_sigma0``, paths and covariance reset) centred on the
relaxation's best point, for the remaining generations. Under an exact penalty the feasible
optimum beside an infeasible low-energy region (the strict preset's arrival-limited strip next
to the slow box corner) has a basin that CMA-ES from the box centre almost never enters; the
relaxation's optimum lies in it. ``best_f`` is a value of the problem itself, +inf before the
restart. With ``ask``/``tell``, the values are those of ``objective(state, problem)``: the
relaxation's while ``state.phase == 0``, the problem's after.

Restarts (``restarts > 0``): when one of the criteria ``tolfun``/``tolx``/``conditioncov`` fires on
the problem itself before ``max_generations``, the run restarts with a fresh distribution
(``sigma0``, paths and covariance reset) at a mean drawn uniformly in the box, keeping its best
point, at most ``restarts`` times; the generation limit counts all of them. This is the restart
strategy of Auger & Hansen (CEC 2005) without the population doubling (lambda is a static shape
here): a converged run spends the rest of its budget on other basins instead of stopping.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .base import (
    BoxProblem,
    ConfigBase,
    Result,
    as_raw_key,
    build,
    check_choice,
    check_range,
    finite_mean,
    pytree_dataclass,
)

__all__ = [
    "Config",
    "State",
    "ask",
    "box_transform",
    "box_transform_inverse",
    "init",
    "make",
    "metrics",
    "name",
    "objective",
    "result",
    "run_block",
    "run_lanes_block",
    "step",
    "tell",
]

RUNNING, MAX_GENERATIONS, TOLFUN, TOLX, CONDITION, NUMERICS = range(6)
# Hyperparameters passed to the jitted step as traced values (changing them does not recompile).
DYNAMIC = (
    "max_generations",
    "function_tolerance",
    "step_tolerance",
    "condition_limit",
    "sigma0",
    "relaxed_fraction",
    "restart_sigma0",
    "restarts",
    "clip_penalty",
)
REASONS = {
    RUNNING: "running",
    MAX_GENERATIONS: "maximum number of generations reached",
    TOLFUN: "tolfun: range of recent objective values below function_tolerance",
    TOLX: "tolx: step size in every coordinate below step_tolerance",
    CONDITION: "conditioncov: condition number of the covariance above condition_limit",
    NUMERICS: "non-finite mean, step size or covariance",
}


@dataclasses.dataclass(frozen=True)
class Config(ConfigBase):
    """CMA-ES hyperparameters (old option names in ``ALIASES`` are accepted by ``from_dict``).

    Attributes:
        population_size: lambda; ``None`` = ``4 + floor(3 ln d)``.
        mu: number of parents; ``None`` = ``lambda // 2``.
        sigma0: initial standard deviation as a fraction of each box width (scaled variables).
        x0: initial mean in ORIGINAL variables (d values inside the box); ``None`` = box centre.
        max_generations: generation limit.
        function_tolerance: stop when recent objective values span less than this (Hansen's
            ``tolfun``), objective units.
        step_tolerance: stop when all coordinate standard deviations are below this (Hansen's
            ``tolx``), scaled variables.
        function_tolerance_window: generations of best values in the tolfun test; ``None`` =
            ``10 + ceil(30 d / lambda)``.
        condition_limit: stop when the covariance's condition number exceeds this.
        relaxed_fraction: on a problem with a ``relaxation``, at most this fraction of
            ``max_generations`` is spent on the relaxation (it ends earlier when one of the
            stopping criteria above fires on it); 0 skips the relaxation.
        restart_sigma0: ``sigma0`` of the restart on the problem from the relaxation's best point.
        bound_handling: 'transform' (the smooth box transformation above) or 'clip': evaluate the
            projection of each sample onto the box and rank samples by the value plus
            ``clip_penalty * sum(((x - clip(x)) / width)**2)`` (Hansen's boundary handling by
            projection with a quadratic penalty on the distance; the penalty keeps the
            distribution from drifting outside, where the value is flat).
        clip_penalty: weight of that distance penalty, in objective units.
        restarts: at most this many restarts from a uniform random mean after a convergence
            criterion fired on the problem itself (0: stop there).
    """

    population_size: int | None = None
    mu: int | None = None
    sigma0: float = 0.3
    x0: tuple[float, ...] | None = None
    max_generations: int = 1000
    function_tolerance: float = 1e-11
    step_tolerance: float = 1e-11
    function_tolerance_window: int | None = None
    condition_limit: float = 1e14
    relaxed_fraction: float = 0.0
    restart_sigma0: float = 0.1
    restarts: int = 0
    bound_handling: str = "transform"
    clip_penalty: float = 1.0

    ALIASES: ClassVar[dict[str, str]] = {
        "tolfun": "function_tolerance",
        "tolx": "step_tolerance",
        "tolfun_window": "function_tolerance_window",
        "bounds": "bound_handling",
    }

    def __post_init__(self) -> None:
        if self.population_size is not None:
            check_range("population_size", self.population_size, 2, None, integer=True)
        if self.mu is not None:
            check_range("mu", self.mu, 1, self.population_size, integer=True)
        check_range("sigma0", self.sigma0, 0.0, None, low_open=True)
        if self.x0 is not None:
            x0 = tuple(float(v) for v in np.asarray(self.x0, dtype=np.float64).reshape(-1))
            object.__setattr__(self, "x0", x0)
        check_range("max_generations", self.max_generations, 1, None, integer=True)
        check_range("function_tolerance", self.function_tolerance, 0.0, None)
        check_range("step_tolerance", self.step_tolerance, 0.0, None)
        if self.function_tolerance_window is not None:
            check_range(
                "function_tolerance_window", self.function_tolerance_window, 1, None, integer=True
            )
        check_range("condition_limit", self.condition_limit, 1.0, None, low_open=True)
        check_range("relaxed_fraction", self.relaxed_fraction, 0.0, 1.0, high_open=True)
        check_range("restart_sigma0", self.restart_sigma0, 0.0, None, low_open=True)
        check_range("restarts", self.restarts, 0, None, integer=True)
        check_choice("bound_handling", self.bound_handling, ("transform", "clip"))
        check_range("clip_penalty", self.clip_penalty, 0.0, None)


class Constants(NamedTuple):
    """Strategy constants derived from the dimension d and the config (Hansen 2016, Table 1)."""

    lam: int
    mu: int
    weights: np.ndarray
    mu_eff: float
    c_sigma: float
    d_sigma: float
    c_c: float
    c_1: float
    c_mu: float
    chi_n: float
    window: int


def constants(d: int, config: Config) -> Constants:
    """Default CMA-ES constants for dimension ``d``."""
    lam = config.population_size or 4 + math.floor(3 * math.log(d))
    mu = config.mu or lam // 2
    if mu > lam:
        raise ValueError(f"mu must be <= population_size ({lam}), got {mu}")
    # Hansen's ln((lambda+1)/2) - ln(i); a user mu above lambda/2 uses ln(mu+1/2) to stay positive.
    w = math.log(max((lam + 1) / 2, mu + 0.5)) - np.log(np.arange(1, mu + 1))
    weights = w / w.sum()
    mu_eff = float(1.0 / np.sum(weights**2))
    c_sigma = (mu_eff + 2) / (d + mu_eff + 5)
    d_sigma = 1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (d + 1)) - 1) + c_sigma
    c_c = (4 + mu_eff / d) / (d + 4 + 2 * mu_eff / d)
    c_1 = 2 / ((d + 1.3) ** 2 + mu_eff)
    c_mu = min(1 - c_1, 2 * (mu_eff - 2 + 1 / mu_eff) / ((d + 2) ** 2 + mu_eff))
    chi_n = math.sqrt(d) * (1 - 1 / (4 * d) + 1 / (21 * d * d))
    window = config.function_tolerance_window or 10 + math.ceil(30 * d / lam)
    return Constants(lam, mu, weights, mu_eff, c_sigma, d_sigma, c_c, c_1, c_mu, chi_n, window)


def _margins(lower: jax.Array, upper: jax.Array) -> tuple[jax.Array, jax.Array]:
    width = upper - lower
    return (
        jnp.minimum(width / 2, (1 + jnp.abs(lower)) / 20),
        jnp.minimum(width / 2, (1 + jnp.abs(upper)) / 20),
    )


def box_transform(x: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """Map unbounded points (..., d) into the box [lower, upper] (pycma's lin-quad transform)."""
    al, au = _margins(lower, upper)
    width = upper - lower
    start = lower - 2 * al - width / 2
    period = 2 * (width + al + au)
    far = (x < start) | (x > upper + 2 * au + width / 2)
    x = jnp.where(far, x - period * jnp.floor((x - start) / period), x)
    x = jnp.where(x > upper + au, 2 * (upper + au) - x, x)
    x = jnp.where(x < lower - 3 * al, 2 * (lower - al) - x, x)
    y = jnp.where(
        x < lower + al,
        lower + (x - (lower - al)) ** 2 / (4 * al),
        jnp.where(x < upper - au, x, upper - (x - (upper + au)) ** 2 / (4 * au)),
    )
    return jnp.clip(y, lower, upper)


def _to_box(x: jax.Array, lower: jax.Array, upper: jax.Array, bounds: str) -> jax.Array:
    """Genotype -> evaluated point in the box: ``box_transform`` or projection (``'clip'``)."""
    return box_transform(x, lower, upper) if bounds == "transform" else jnp.clip(x, lower, upper)


def _from_box(y: jax.Array, lower: jax.Array, upper: jax.Array, bounds: str) -> jax.Array:
    """A genotype of box points y: the transform's pre-image, or y itself under ``'clip'``."""
    return box_transform_inverse(y, lower, upper) if bounds == "transform" else y


def box_transform_inverse(y: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """A pre-image in [lower - a_l, upper + a_u] of box points y (..., d) under ``box_transform``."""
    al, au = _margins(lower, upper)
    return jnp.where(
        y < lower + al,
        lower - al + jnp.sqrt(jnp.maximum(4 * al * (y - lower), 0.0)),
        jnp.where(y < upper - au, y, upper + au - jnp.sqrt(jnp.maximum(4 * au * (upper - y), 0.0))),
    )


@pytree_dataclass
class State:
    """CMA-ES state (a pytree of arrays; scaled variables).

    Attributes:
        key: (2,) uint32 PRNG key.
        mean: (d,) distribution mean in the unbounded genotype space (see ``box_transform``).
        sigma: () global step size.
        cov: (d, d) covariance matrix C.
        p_sigma, p_c: (d,) evolution paths.
        generation: () int32 generations done (both phases).
        n_fev: () int32 objective evaluations (both phases).
        best_x: (d,) best evaluated point of the problem (in the box), best_f: () its value
            (+inf while on the relaxation).
        phase: () int32, 0 on the problem's relaxation, 1 on the problem itself.
        phase_generation: () int32 generations done in the current phase.
        relaxed_x: (d,) best point of the relaxation, relaxed_f: () its relaxed value.
        values: (lambda,) objective values of the last generation (+inf before the first).
        best_history: (window,) best value of each of the last generations (NaN before).
        stop_code: () int32, 0 while running (see ``REASONS``).
        n_restarts: () int32 restarts after convergence so far (``Config.restarts``).
    """

    key: jax.Array
    mean: jax.Array
    sigma: jax.Array
    cov: jax.Array
    p_sigma: jax.Array
    p_c: jax.Array
    generation: jax.Array
    n_fev: jax.Array
    best_x: jax.Array
    best_f: jax.Array
    phase: jax.Array
    phase_generation: jax.Array
    relaxed_x: jax.Array
    relaxed_f: jax.Array
    values: jax.Array
    best_history: jax.Array
    stop_code: jax.Array
    n_restarts: jax.Array


def _relaxes(problem: BoxProblem, config: Config) -> bool:
    """Whether a run starts on ``problem.relaxation``."""
    return problem.relaxation is not None and config.relaxed_fraction > 0


def init(key: jax.Array, problem: BoxProblem, config: Config | None = None) -> State:
    """Initial distribution (no evaluations yet); ``x0`` must lie in the box."""
    config = config or Config()
    c = constants(problem.dim, config)
    lower, upper = problem.scaled_bounds()
    dt = lower.dtype
    if config.x0 is None:
        mean = 0.5 * (lower + upper)
    else:
        x0 = np.asarray(config.x0)
        if x0.shape != (problem.dim,) or np.any(x0 < problem.lower) or np.any(x0 > problem.upper):
            raise ValueError(
                f"x0 must be {problem.dim} values inside [lower, upper], got {list(config.x0)}"
            )
        mean = _from_box(
            problem.to_scaled(jnp.asarray(x0, dt)), lower, upper, config.bound_handling
        )
    start = _to_box(mean, lower, upper, config.bound_handling)
    return State(
        key=as_raw_key(key),
        generation=jnp.int32(0),
        n_fev=jnp.int32(0),
        best_x=start,
        best_f=jnp.asarray(jnp.inf, dt),
        phase=jnp.int32(0 if _relaxes(problem, config) else 1),
        relaxed_x=start,
        relaxed_f=jnp.asarray(jnp.inf, dt),
        values=jnp.full((c.lam,), jnp.inf, dt),
        stop_code=jnp.int32(RUNNING),
        n_restarts=jnp.int32(0),
        **_distribution(mean, jnp.asarray(config.sigma0, dt), lower, upper, c.window),
    )


def _distribution(
    mean: jax.Array, sigma0: jax.Array, lower: jax.Array, upper: jax.Array, window: int
) -> dict[str, jax.Array]:
    """A fresh search distribution at genotype ``mean``: the State fields a (re)start resets."""
    width = upper - lower
    ref = jnp.mean(width)
    zeros = jnp.zeros_like(mean)
    return {
        "mean": mean,
        "sigma": sigma0 * ref,
        "cov": jnp.diag((width / ref) ** 2),
        "p_sigma": zeros,
        "p_c": zeros,
        "phase_generation": jnp.int32(0),
        "best_history": jnp.full((window,), jnp.nan, mean.dtype),
    }


def _restarted(
    state: State, centre: jax.Array, sigma0: jax.Array, lower, upper, config: Config, **fields
) -> State:
    """``state`` with a fresh distribution at box point ``centre`` (and ``fields`` replaced)."""
    window = constants(centre.shape[-1], config).window
    return state.replace(
        values=jnp.full_like(state.values, jnp.inf),
        stop_code=jnp.int32(RUNNING),
        **fields,
        **_distribution(
            _from_box(centre, lower, upper, config.bound_handling),
            sigma0.astype(lower.dtype),
            lower,
            upper,
            window,
        ),
    )


class _Sample(NamedTuple):
    """What ``_tell`` needs of ``_ask``'s sampling (scaled variables)."""

    key: jax.Array  # the state's next PRNG key
    k_restart: jax.Array  # the key of a restart's random mean
    eigval: jax.Array  # (d,) eigenvalues of C (clipped at 0), ascending
    basis: jax.Array  # (d, d) eigenvectors of C
    scales: jax.Array  # (d,) sqrt(eigval)
    y: jax.Array  # (lambda, d) steps before sigma: x = mean + sigma * y
    x: jax.Array  # (lambda, d) genotypes


def _ask(
    state: State, hyper: dict[str, jax.Array], problem: BoxProblem, config: Config
) -> tuple[jax.Array, _Sample]:
    """lambda samples: their evaluated box points (lambda, d) and the sampling (scaled)."""
    c = constants(problem.dim, config)
    lower, upper = problem.scaled_bounds()
    dt = lower.dtype
    key, k_z, k_restart = jax.random.split(state.key, 3)
    eigval, basis = jnp.linalg.eigh(state.cov)
    eigval = jnp.maximum(eigval, 0.0)
    scales = jnp.sqrt(eigval)
    z = jax.random.normal(k_z, (c.lam, problem.dim), dt)
    y = (z * scales) @ basis.T
    x = state.mean + state.sigma * y
    x_eval = _to_box(x, lower, upper, config.bound_handling)
    return x_eval, _Sample(key, k_restart, eigval, basis, scales, y, x)


def _tell(
    state: State,
    x_eval: jax.Array,
    sample: _Sample,
    f: jax.Array,
    hyper: dict[str, jax.Array],
    problem: BoxProblem,
    config: Config,
    relaxed: bool,
) -> State:
    """The update from the values f (lambda,) of ``_ask``'s points x_eval, on ``problem``
    (``relaxed=False``) or on its relaxation (``relaxed=True``)."""
    c = constants(problem.dim, config)
    lower, upper = problem.scaled_bounds()
    dt = lower.dtype
    weights = jnp.asarray(c.weights, dt)
    key, k_restart, eigval, basis, scales, y, x = sample
    f_sel = f  # what selection ranks: the value, plus the distance penalty under 'clip'
    if config.bound_handling == "clip":
        outside = jnp.sum(((x - x_eval) / (upper - lower)) ** 2, axis=-1)
        f_sel = f + hyper["clip_penalty"].astype(dt) * outside
    order = jnp.argsort(f_sel, stable=True)
    y_sel = y[order[: c.mu]]
    y_w = weights @ y_sel
    mean = state.mean + state.sigma * y_w
    inv_sqrt_y = basis @ ((basis.T @ y_w) / jnp.where(scales > 0, scales, jnp.inf))
    p_sigma = (1 - c.c_sigma) * state.p_sigma + math.sqrt(
        c.c_sigma * (2 - c.c_sigma) * c.mu_eff
    ) * inv_sqrt_y
    generation = state.generation + 1
    phase_generation = state.phase_generation + 1
    norm_ps = jnp.linalg.norm(p_sigma)
    h_sigma = (
        norm_ps / jnp.sqrt(1 - (1 - c.c_sigma) ** (2.0 * phase_generation))
        < (1.4 + 2 / (problem.dim + 1)) * c.chi_n
    ).astype(dt)
    p_c = (1 - c.c_c) * state.p_c + h_sigma * math.sqrt(c.c_c * (2 - c.c_c) * c.mu_eff) * y_w
    delta_h = (1 - h_sigma) * c.c_c * (2 - c.c_c)
    rank_mu = (y_sel * weights[:, None]).T @ y_sel
    cov = (
        (1 + c.c_1 * delta_h - c.c_1 - c.c_mu) * state.cov
        + c.c_1 * jnp.outer(p_c, p_c)
        + c.c_mu * rank_mu
    )
    cov = 0.5 * (cov + cov.T)
    sigma = state.sigma * jnp.exp(c.c_sigma / c.d_sigma * (norm_ps / c.chi_n - 1))

    i_best = jnp.argmin(f)  # the best evaluated point (in the box) of this generation
    gen_best = f[i_best]
    if relaxed:
        better = gen_best < state.relaxed_f
        relaxed_x = jnp.where(better, x_eval[i_best], state.relaxed_x)
        relaxed_f = jnp.where(better, gen_best, state.relaxed_f)
        best_x, best_f = state.best_x, state.best_f
    else:
        better = gen_best < state.best_f
        best_x = jnp.where(better, x_eval[i_best], state.best_x)
        best_f = jnp.where(better, gen_best, state.best_f)
        relaxed_x, relaxed_f = state.relaxed_x, state.relaxed_f
    history = jnp.roll(state.best_history, -1).at[-1].set(f_sel[order[0]])

    span = jnp.maximum(jnp.max(history), jnp.max(f_sel)) - jnp.minimum(
        jnp.min(history), jnp.min(f_sel)
    )
    tolfun = (phase_generation >= c.window) & (span < hyper["function_tolerance"])
    tolx = jnp.all(sigma * jnp.sqrt(jnp.diag(cov)) < hyper["step_tolerance"]) & jnp.all(
        sigma * jnp.abs(p_c) < hyper["step_tolerance"]
    )
    condition = eigval[-1] > hyper["condition_limit"] * jnp.maximum(eigval[0], 0.0)
    finite = jnp.all(jnp.isfinite(mean)) & jnp.isfinite(sigma) & jnp.all(jnp.isfinite(cov))
    stop = jnp.select(
        [~finite, generation >= hyper["max_generations"], tolfun, tolx, condition],
        [NUMERICS, MAX_GENERATIONS, TOLFUN, TOLX, CONDITION],
        RUNNING,
    ).astype(jnp.int32)
    # A non-finite update is not applied, so the state stays usable.
    new = State(
        key=key,
        mean=jnp.where(finite, mean, state.mean),
        sigma=jnp.where(finite, sigma, state.sigma),
        cov=jnp.where(finite, cov, state.cov),
        p_sigma=jnp.where(finite, p_sigma, state.p_sigma),
        p_c=jnp.where(finite, p_c, state.p_c),
        generation=generation,
        n_fev=state.n_fev + c.lam,
        best_x=best_x,
        best_f=best_f,
        phase=state.phase,
        phase_generation=phase_generation,
        relaxed_x=relaxed_x,
        relaxed_f=relaxed_f,
        values=f,
        best_history=history,
        stop_code=stop,
        n_restarts=state.n_restarts,
    )
    if not relaxed:
        converged = (stop == TOLFUN) | (stop == TOLX) | (stop == CONDITION)
        again = converged & (state.n_restarts < hyper["restarts"])
        mean0 = jax.random.uniform(k_restart, (problem.dim,), dt, lower, upper)
        fresh = _restarted(
            new, mean0, hyper["sigma0"], lower, upper, config, n_restarts=state.n_restarts + 1
        )
        return jax.tree_util.tree_map(lambda a, b: jnp.where(again, a, b), fresh, new)
    # The relaxation ends on its own criterion or its share of the generations; the problem
    # itself then restarts from the relaxation's best point.
    limit = jnp.floor(hyper["relaxed_fraction"] * hyper["max_generations"]).astype(jnp.int32)
    switch = (stop != RUNNING) & (stop != MAX_GENERATIONS) | (generation >= limit)
    switch = switch & (generation < hyper["max_generations"])
    restart = _restarted(
        new, relaxed_x, hyper["restart_sigma0"], lower, upper, config, phase=jnp.int32(1)
    )
    return jax.tree_util.tree_map(lambda a, b: jnp.where(switch, a, b), restart, new)


def _metrics(state: State) -> dict[str, jax.Array]:
    """History fields: best_f, mean_f (mean of the last generation's finite values), n_fev, ...

    Both are values of the problem itself: +inf while the run is on its relaxation.
    """
    return {
        "best_f": state.best_f,
        "mean_f": jnp.where(state.phase == 0, jnp.inf, finite_mean(state.values)),
        "n_fev": state.n_fev,
        "n_gev": jnp.int32(0),
        "stopped": state.stop_code != RUNNING,
    }


def result(state: State, problem: BoxProblem, config: Config | None = None) -> Result:
    """Best evaluated point (original variables, inside the box) and the stopping status.

    While the run is still on the relaxation, ``x`` is the relaxation's best point and ``fun``
    is +inf (no point of the problem itself has been evaluated yet).
    """
    code = int(state.stop_code)
    relaxed = int(state.phase) == 0
    reason = REASONS[code] + (" (on the relaxation)" if relaxed else "")
    if int(state.n_restarts):
        reason += f" after {int(state.n_restarts)} restarts"
    return Result(
        x=problem.box_points(state.relaxed_x if relaxed else state.best_x),
        fun=float(state.best_f),
        n_fev=int(state.n_fev),
        n_gev=0,
        n_steps=int(state.generation),
        stopped=code != RUNNING,
        reason=reason,
    )


_METHOD = build(
    "cmaes",
    Config,
    init=init,
    result=result,
    metrics=_metrics,
    dynamic=DYNAMIC,
    ask=_ask,
    tell=_tell,
    two_stage=True,
)
name = _METHOD.name
step, ask, tell, objective = _METHOD.step, _METHOD.ask, _METHOD.tell, _METHOD.objective
metrics, make, run_block = _METHOD.metrics, _METHOD.make, _METHOD.run_block
run_lanes_block = _METHOD.run_lanes_block
