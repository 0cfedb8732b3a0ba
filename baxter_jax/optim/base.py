"""The one optimizer interface: box problems, pytree states, results, checkpoints and the driver.

Every optimizer module (:mod:`.ga`, :mod:`.cmaes`, :mod:`.multistart`) is an :class:`Optimizer`:

* ``name``: its name in checkpoints and records ("ga", "cmaes", "multistart");
* ``Config``: frozen dataclass of hyperparameters, validated on construction
  (``Config.from_dict`` rejects unknown keys and maps old option names, see :class:`ConfigBase`);
* ``init(key, problem, config) -> State``: not necessarily jit-able (it may use host-side
  quasi-random numbers), evaluates the initial population / trial points;
* ``step(state, problem, config) -> State``: one generation or a fixed block of iterations,
  jitted (compiled once per problem structure, i.e. everything but the box, which is a traced
  input, and per "structural" config; the hyperparameters listed in
  the module's ``DYNAMIC`` are passed as traced scalars, so changing them does not recompile);
  a stopped state is returned unchanged; ``step`` may itself be called inside ``jax.jit``;
* ``result(state, problem, config) -> Result``: host-side summary in the ORIGINAL variables;
* ``metrics(state) -> dict``: jitted history fields (best_f, mean_f, n_fev, n_gev, stopped);
* ``make(problem, config) -> Bound``: the same functions with the problem and config bound.

The population methods (GA, CMA-ES) also have the evosax-style pair, for objectives evaluated
outside JAX (both jitted):

* ``ask(state, problem, config) -> (state, x)``: the candidates x (pop, d) in ORIGINAL
  variables, what the objective receives;
* ``tell(state, x, values, problem, config) -> state``: the update from their values (pop,);
* ``objective(state, problem) -> BoxProblem``: whose ``fun`` gives those values (the
  relaxation while a two-stage run is on it, else the problem).

``step`` is exactly ``ask``, one batched evaluation, ``tell``: on the CPU a host loop of
ask/tell gives bitwise the states of ``step``. The private parts are assembled once, by
:func:`build`.

Every jitted function that traces ``problem.fun`` is compiled with ``problem.compiler_options``
(see :func:`problem_jit`): MJX on XLA:CPU needs its fusion pass disabled, per compiled function.

States are frozen dataclass pytrees of arrays (``state.replace(...)``), saved bit-exactly with
:func:`save_state` / :func:`load_state`. A NaN objective value is stored as +inf everywhere
(:func:`clean_values`), so it can never be the best.

Optimizers work on scaled variables ``z = x * problem.scale`` (the study optimizes B*1e4 and
C*1e2); the objective always receives original variables ``x = z / scale``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import inspect
import io
import json
import math
import os
import time
import zipfile
from collections.abc import Callable, Hashable, Mapping, Sequence
from functools import partial
from typing import Any, ClassVar, Protocol, Self, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from baxter_jax.choices import DEFAULT_BLOCK_STEPS  # the studies' block_steps (run()'s is 1)
from baxter_jax.util.io import TMP_SUFFIX, dumps_strict, read_json, write_bytes_atomic

__all__ = [
    "DEFAULT_BLOCK_STEPS",
    "BoxProblem",
    "ConfigBase",
    "Method",
    "Optimizer",
    "Result",
    "RunOutput",
    "build",
    "clean_values",
    "from_dict",
    "load_state",
    "problem_jit",
    "program_key",
    "pytree_dataclass",
    "read_checkpoint",
    "reflect_into_box",
    "resolve_aliases",
    "run",
    "run_lanes",
    "save_state",
]

BatchFun = Callable[[jax.Array], jax.Array]
BatchValueAndGrad = Callable[[jax.Array], tuple[jax.Array, jax.Array]]

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass whose fields are all pytree leaves (jit/npz friendly)."""
    cls = dataclasses.dataclass(frozen=True)(cls)

    def replace(self: T, **changes: Any) -> T:
        return dataclasses.replace(self, **changes)

    cls.replace = replace  # type: ignore[attr-defined]
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


def resolve_aliases(cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with the old option names of ``cls.ALIASES`` replaced by the current ones.

    Raises ``ValueError`` if an option is given under both names.
    """
    out = dict(values)
    for old, new in getattr(cls, "ALIASES", {}).items():
        if old in out:
            if new in out:
                raise ValueError(
                    f"{cls.__module__}.{cls.__name__}: option {new!r} is given twice, also under "
                    f"its old name {old!r}; give only {new!r}"
                )
            out[new] = out.pop(old)
    return out


def from_dict(cls: type[T], values: Mapping[str, Any]) -> T:
    """Build config ``cls`` from a mapping: old names mapped, unknown keys rejected (listed)."""
    values = resolve_aliases(cls, values)
    allowed = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(values) - set(allowed))
    if unknown:
        raise ValueError(
            f"unknown {cls.__module__}.{cls.__name__} option(s) {unknown}; allowed: {allowed}"
        )
    return cls(**values)


class ConfigBase:
    """Base of the optimizers' frozen ``Config`` dataclasses: ``from_dict`` and old names.

    ``ALIASES`` maps an old option name to its current field (``{"tolfun":
    "function_tolerance"}``), so that TOML files, ``--option`` values and the
    ``optimizer_config`` of stored runs written with the old name keep loading.
    """

    ALIASES: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Self:
        """Build from a mapping (e.g. a TOML table); unknown keys raise ``ValueError``."""
        return from_dict(cls, values)

    @classmethod
    def resolve_aliases(cls, values: Mapping[str, Any]) -> dict[str, Any]:
        """``values`` with old option names replaced by the current ones (see ``ALIASES``)."""
        return resolve_aliases(cls, values)


def split_config(
    config: Any, dynamic: Sequence[str], dtype: Any = None
) -> tuple[Any, dict[str, jax.Array]]:
    """Split a config into a canonical static part and traced hyperparameters.

    The ``dynamic`` fields become jax scalars (so changing them does not recompile a jitted
    step), int32 or ``dtype`` (default: the JAX default float), and are reset to their class
    defaults in the returned static config, which is the hashable key of the compilation cache.
    """
    dtype = float if dtype is None else dtype
    defaults = type(config)()
    static = dataclasses.replace(config, **{k: getattr(defaults, k) for k in dynamic})
    hyper = {}
    for k in dynamic:
        v = getattr(config, k)
        hyper[k] = jnp.asarray(v, jnp.int32 if isinstance(v, (int, np.integer)) else dtype)
    return static, hyper


def by_phase(
    fn: Callable[..., Any], state: Any, hyper: Any, problem: BoxProblem, config: Any
) -> Any:
    """``fn(state, hyper, problem, config, relaxed=...)`` of a two-stage run: on the problem's
    relaxation while ``state.phase == 0``, on the problem itself after (traced ``lax.cond``)."""
    if problem.relaxation is None:
        return fn(state, hyper, problem, config, relaxed=False)
    return jax.lax.cond(
        state.phase == 0,
        lambda s: fn(s, hyper, problem, config, relaxed=True),
        lambda s: fn(s, hyper, problem, config, relaxed=False),
        state,
    )


class _Structure:
    """A problem without its box: the static part of a jitted optimizer function's key.

    Problems equal in everything but their bounds (the same ``fun`` and ``value_and_grad``
    objects, scale, dtype, options and relaxation functions) share one compiled program; the
    box goes in as traced scaled bounds (:func:`problem_jit`).
    """

    def __init__(self, problem: BoxProblem) -> None:
        self.problem = problem
        relaxed = problem.relaxation
        options = problem.compiler_options
        self._key = (
            problem.fun,
            problem.value_and_grad,
            problem.scale.tobytes(),
            problem.names,
            problem.dtype,
            tuple(sorted(options.items())) if options else (),
            None if relaxed is None else (relaxed.fun, relaxed.value_and_grad, relaxed.dtype),
            problem.staged,
        )

    def __hash__(self) -> int:
        return hash(self._key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Structure) and self._key == other._key

    def with_bounds(self, bounds: tuple[jax.Array, jax.Array]) -> BoxProblem:
        """The problem with traced scaled bounds (its numpy ``lower``/``upper`` are removed, so a
        traced use of them fails loudly instead of baking in another problem's box)."""

        def rebuilt(problem: BoxProblem, relaxation: BoxProblem | None) -> BoxProblem:
            new = copy.copy(problem)
            object.__setattr__(new, "lower", None)
            object.__setattr__(new, "upper", None)
            object.__setattr__(new, "relaxation", relaxation)
            object.__setattr__(new, "_traced_bounds", bounds)
            return new

        relaxed = self.problem.relaxation
        return rebuilt(self.problem, None if relaxed is None else rebuilt(relaxed, None))


def program_key(problem: BoxProblem) -> Hashable:
    """Equal for problems that share every compiled optimizer program (all but the box)."""
    return _Structure(problem)


def problem_jit(
    fun: Callable[..., Any] | None = None, *, static_argnames: Sequence[str] = ("problem", "config")
) -> Any:
    """``jax.jit`` with ``static_argnames`` whose XLA options come from the ``problem`` argument.

    ``jax.jit`` fixes compiler options when it wraps a function, while a module-level step serves
    many problems; so one jitted version is kept per distinct ``problem.compiler_options``. Use as
    ``@problem_jit`` or ``@problem_jit(static_argnames=("problem",))``; ``problem`` may be passed
    by position or by keyword. A static ``problem`` is static without its box: its scaled bounds
    are a traced input, so problems that differ only in their box (the study's 'paper' and
    'paper-t5' presets) compile once.
    """
    if fun is None:
        return partial(problem_jit, static_argnames=static_argnames)
    signature = inspect.signature(fun)
    traced_box = "problem" in static_argnames

    def with_box(*args: Any, _box: Any = None, **kwargs: Any) -> Any:
        if traced_box:
            kwargs["problem"] = kwargs["problem"].with_bounds(_box)
        return fun(*args, **kwargs)

    jitted: dict[tuple[tuple[str, Any], ...], Callable[..., Any]] = {}

    @functools.wraps(fun)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        arguments = signature.bind(*args, **kwargs).arguments
        problem = arguments["problem"]
        options = problem.compiler_options
        key = tuple(sorted(options.items())) if options else ()
        if key not in jitted:
            jitted[key] = jax.jit(
                with_box, static_argnames=tuple(static_argnames), compiler_options=dict(key) or None
            )
        if traced_box:
            arguments["problem"] = _Structure(problem)
            arguments["_box"] = problem.scaled_bounds()
        return jitted[key](**arguments)

    return wrapper


@problem_jit(static_argnames=("problem",))
def evaluate_scaled(z: jax.Array, problem: BoxProblem) -> jax.Array:
    """Jitted :meth:`BoxProblem.eval_scaled` (compiled once per problem structure and batch
    shape)."""
    return problem.eval_scaled(z)


def check_range(
    name: str,
    value: float,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
) -> None:
    """Raise ``ValueError`` naming ``name``, ``value`` and the allowed range if out of range."""
    lo_b = "(" if low_open or low is None else "["
    hi_b = ")" if high_open or high is None else "]"
    allowed = f"{lo_b}{'-inf' if low is None else low}, {'inf' if high is None else high}{hi_b}"
    kind = "an integer" if integer else "a number"
    message = f"{name} must be {kind} in {allowed}, got {value!r}"
    if integer and (isinstance(value, bool) or not isinstance(value, (int, np.integer))):
        raise ValueError(message)
    if not integer and (
        isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))
    ):
        raise ValueError(message)
    bad = not math.isfinite(float(value))  # an option is a number: never NaN or +-inf
    if low is not None:
        bad |= value <= low if low_open else value < low
    if high is not None:
        bad |= value >= high if high_open else value > high
    if bad:
        raise ValueError(message)


def check_choice(name: str, value: Any, choices: Sequence[Any]) -> None:
    """Raise ``ValueError`` if ``value`` is not one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class BoxProblem:
    """A batched, box-constrained minimization problem ``min f(x), lower <= x <= upper``.

    Attributes:
        lower, upper: (d,) bounds in the original variables, ``lower < upper`` elementwise.
        fun: maps a jax array (n, d) of points (original variables) to (n,) objective values;
            must be batched and jit-traceable. NaN values are treated as +inf by every optimizer.
        value_and_grad: optional (n, d) -> ((n,), (n, d)) with the gradient in original
            variables; if absent, gradient methods use ``jax.value_and_grad`` of ``sum(fun)``.
        scale: optional (d,) positive factors; optimizers work on ``z = x * scale``.
        names: optional names of the d variables.
        compiler_options: optional XLA compiler options for every jitted optimizer function
            that traces ``fun`` (e.g. :func:`baxter_jax.cpu_compiler_options` for MJX on CPU).
        relaxation: optional problem with the same box and scale whose objective drops the
            constraints that ``fun`` penalizes (e.g. the energy without the strict penalty).
            CMA-ES and the multistart (``relaxed_fraction > 0``) solve it first and start on
            ``fun`` from its solution (a two-stage penalty continuation); the GA ignores it.
            It may not have a relaxation of its own.
        staged: optional pair ``(fun(x, relaxed), value_and_grad(x, relaxed))`` of a problem
            with a relaxation: both stages as one traced function, whose values and gradients
            are the relaxation's where the traced bool ``relaxed`` is true and the problem's
            otherwise (to rounding: XLA may fuse the one program otherwise than each stage's).
            With it, the multistart and CMA-ES evaluate both stages of a two-stage run with one
            copy of the objective in their compiled steps instead of one per stage
            (:meth:`at_stage`).
        dtype: optional float dtype of the optimizers' state (bounds, points, draws); default
            the JAX default float dtype. Give the objective's dtype so that a float32 problem
            runs the same (bit for bit) whether or not ``jax_enable_x64`` is on.

    Hashing is by identity, so a problem can be a static argument of ``jax.jit``; the
    optimizers' own jitted functions (:func:`problem_jit`) key it by its structure instead and
    take its box as a traced input.
    """

    lower: np.ndarray
    upper: np.ndarray
    fun: BatchFun
    value_and_grad: BatchValueAndGrad | None = None
    scale: np.ndarray | None = None
    names: tuple[str, ...] = ()
    compiler_options: Mapping[str, Any] | None = None
    relaxation: BoxProblem | None = None
    staged: tuple[Callable[..., jax.Array], Callable[..., tuple[jax.Array, jax.Array]]] | None = (
        None
    )
    dtype: Any = None

    def __post_init__(self) -> None:
        lower = np.array(self.lower, dtype=np.float64)
        upper = np.array(self.upper, dtype=np.float64)
        if lower.ndim != 1 or lower.size == 0 or lower.shape != upper.shape:
            raise ValueError(
                f"lower and upper must be non-empty 1-D arrays of equal shape, got "
                f"{lower.shape} and {upper.shape}"
            )
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError(f"bounds must be finite, got lower={lower}, upper={upper}")
        bad = np.flatnonzero(~(lower < upper))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"lower must be < upper elementwise; at index {i}: lower={lower[i]}, "
                f"upper={upper[i]}"
            )
        scale = np.ones_like(lower) if self.scale is None else np.array(self.scale, np.float64)
        if scale.shape != lower.shape or not np.all(np.isfinite(scale) & (scale > 0)):
            raise ValueError(
                f"scale must be a ({lower.size},) array of positive finite numbers, got {scale}"
            )
        if not callable(self.fun):
            raise TypeError(f"fun must be callable, got {self.fun!r}")
        if self.value_and_grad is not None and not callable(self.value_and_grad):
            raise TypeError(f"value_and_grad must be callable or None, got {self.value_and_grad!r}")
        names = tuple(self.names)
        if names and len(names) != lower.size:
            raise ValueError(f"names must have {lower.size} entries, got {len(names)}")
        options = self.compiler_options
        if options is not None and not (
            isinstance(options, Mapping) and all(isinstance(k, str) for k in options)
        ):
            raise TypeError(f"compiler_options must be a mapping with str keys, got {options!r}")
        if self.dtype is not None:
            dtype = np.dtype(self.dtype)
            if dtype not in (np.float32, np.float64):
                raise ValueError(f"dtype must be float32 or float64, got {self.dtype!r}")
            object.__setattr__(self, "dtype", dtype)
        relaxed = self.relaxation
        if relaxed is not None:
            if not isinstance(relaxed, BoxProblem) or relaxed.relaxation is not None:
                raise TypeError(
                    f"relaxation must be a BoxProblem without a relaxation of its own, got "
                    f"{relaxed!r}"
                )
            same = relaxed.lower.shape == lower.shape and all(
                np.array_equal(a, b)
                for a, b in ((relaxed.lower, lower), (relaxed.upper, upper), (relaxed.scale, scale))
            )
            if not same:
                raise ValueError("relaxation must have the same bounds and scale as the problem")
        if self.staged is not None:
            if relaxed is None:
                raise ValueError("staged needs a relaxation: it evaluates both stages")
            if not (len(self.staged) == 2 and all(callable(f) for f in self.staged)):
                raise TypeError(
                    f"staged must be a pair of callables (fun, value_and_grad), got {self.staged!r}"
                )
            object.__setattr__(self, "staged", tuple(self.staged))
        for arr in (lower, upper, scale):
            arr.setflags(write=False)
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "compiler_options", dict(options) if options else None)

    @property
    def dim(self) -> int:
        """Number of variables d."""
        return int(self.scale.size)

    @property
    def float_dtype(self) -> Any:
        """The optimizers' float dtype: ``dtype``, else the JAX default float dtype."""
        return jnp.result_type(float) if self.dtype is None else jnp.dtype(self.dtype)

    def scaled_bounds(self) -> tuple[jax.Array, jax.Array]:
        """(d,) lower and upper bounds in scaled variables, in :attr:`float_dtype`."""
        traced = getattr(self, "_traced_bounds", None)
        if traced is not None:  # inside a jitted optimizer function (see problem_jit)
            return traced
        dt = self.float_dtype
        return (jnp.asarray(self.lower * self.scale, dt), jnp.asarray(self.upper * self.scale, dt))

    def to_original(self, z: jax.Array) -> jax.Array:
        """Map scaled points (..., d) to original variables."""
        return z / jnp.asarray(self.scale, jnp.result_type(z))

    def box_points(self, z: jax.Array) -> np.ndarray:
        """Scaled points (..., d) as original variables in float64 numpy, clipped onto the box.

        A float32 point on a bound can be an ulp outside the float64 box after unscaling; the
        optimizers' results go through this so that every reported point is inside.
        """
        x = np.asarray(z, np.float64) / self.scale
        return np.clip(x, self.lower, self.upper)

    def to_scaled(self, x: jax.Array) -> jax.Array:
        """Map original points (..., d) to scaled variables."""
        return x * jnp.asarray(self.scale, jnp.result_type(x))

    def at_stage(self, relaxed: jax.Array) -> BoxProblem:
        """The stage ``relaxed`` (a traced bool) of a problem with :attr:`staged` functions: a
        problem whose ``fun`` and ``value_and_grad`` are the relaxation's where it is true and
        this problem's otherwise, in one traced computation (for use inside a jitted step)."""
        if self.staged is None:
            raise ValueError("at_stage needs a problem with staged functions")
        fun, value_and_grad = self.staged
        new = copy.copy(self)
        object.__setattr__(new, "fun", lambda x: fun(x, relaxed))
        object.__setattr__(new, "value_and_grad", lambda x: value_and_grad(x, relaxed))
        object.__setattr__(new, "relaxation", None)
        object.__setattr__(new, "staged", None)
        return new

    def eval_scaled(self, z: jax.Array) -> jax.Array:
        """Objective at scaled points (n, d) -> (n,), NaN mapped to +inf."""
        return clean_values(self.fun(self.to_original(z)), z)

    def value_and_grad_scaled(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Objective (n,) and its gradient (n, d) with respect to the SCALED variables.

        Non-finite values become +inf with a zero gradient; NaN gradient entries become 0.
        """
        x = self.to_original(z)
        if self.value_and_grad is not None:
            f, gx = self.value_and_grad(x)
        else:
            f, pullback = jax.vjp(self.fun, x)
            (gx,) = pullback(jnp.ones_like(f))
        f = jnp.asarray(f).astype(z.dtype)
        gz = jnp.asarray(gx).astype(z.dtype) / jnp.asarray(self.scale, z.dtype)
        if f.shape != z.shape[:1] or gz.shape != z.shape:
            raise ValueError(
                f"value_and_grad must map (n, d) to ((n,), (n, d)); got {z.shape} -> "
                f"({f.shape}, {gz.shape})"
            )
        bad = ~jnp.isfinite(f)
        f = jnp.where(jnp.isnan(f), jnp.inf, f)
        gz = jnp.where(bad[:, None] | jnp.isnan(gz), 0.0, gz)
        return f, gz


def reflect_into_box(z: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """Mirror points (..., d) at the bounds (repeatedly) until they lie in [lower, upper]."""
    width = upper - lower
    t = jnp.mod(z - lower, 2.0 * width)
    t = jnp.where(t > width, 2.0 * width - t, t)
    return jnp.clip(lower + t, lower, upper)


def finite_mean(values: jax.Array) -> jax.Array:
    """Mean of the finite entries (inf if there is none): the ``mean_f`` history field."""
    finite = jnp.isfinite(values)
    mean = jnp.sum(jnp.where(finite, values, 0.0)) / jnp.maximum(jnp.sum(finite), 1)
    return jnp.where(jnp.any(finite), mean, jnp.inf)


def clean_values(f: Any, z: jax.Array) -> jax.Array:
    """Objective values (n,) of points z (n, d) in z's dtype, NaN as +inf (never the best)."""
    f = jnp.asarray(f)
    if f.shape != z.shape[:1]:
        raise ValueError(f"the objective must map (n, d) to (n,); got {z.shape} -> {f.shape}")
    f = f.astype(z.dtype)
    return jnp.where(jnp.isnan(f), jnp.inf, f)


@dataclasses.dataclass(frozen=True)
class Result:
    """Host-side summary of an optimizer state.

    Attributes:
        x: (d,) best point found, ORIGINAL variables.
        fun: objective value at ``x`` (+inf if nothing finite was ever seen).
        n_fev: objective evaluations (points evaluated, including finite-difference points).
        n_gev: gradient evaluations (0 for derivative-free methods).
        n_steps: generations (GA, CMA-ES) or the largest per-lane iteration count (multistart).
        stopped: whether the optimizer's own stopping criterion has fired.
        reason: human-readable stopping reason ("running" if not stopped).
    """

    x: np.ndarray
    fun: float
    n_fev: int
    n_gev: int
    n_steps: int
    stopped: bool
    reason: str


class Optimizer(Protocol):
    """What :func:`run` drives: an optimizer module (``ga``, ``cmaes``, ``multistart``) or a
    :class:`Method`; every function takes the problem and the module's ``Config``."""

    name: str
    Config: type

    def init(self, key: jax.Array, problem: BoxProblem, config: Any = None) -> Any: ...

    def step(self, state: Any, problem: BoxProblem, config: Any = None) -> Any: ...

    def result(self, state: Any, problem: BoxProblem, config: Any = None) -> Result: ...

    def metrics(self, state: Any) -> dict[str, jax.Array]: ...


_INT32_MAX = 2**31 - 1


def _host_records(buffers: Mapping[str, np.ndarray], n: int) -> list[dict[str, Any]]:
    """The first ``n`` entries of a block's metric buffers as per-step host records."""
    return [host_metrics({k: v[i] for k, v in buffers.items()}) for i in range(n)]


def host_metrics(m: Mapping[str, jax.Array]) -> dict[str, Any]:
    """The history fields of ``metrics(state)`` as host scalars (float, int, bool)."""
    return {
        "best_f": float(m["best_f"]),
        "mean_f": float(m["mean_f"]),
        "n_fev": int(m["n_fev"]),
        "n_gev": int(m["n_gev"]),
        "stopped": bool(m["stopped"]),
    }


@dataclasses.dataclass(frozen=True)
class Bound:
    """An optimizer's functions with problem and config bound (what ``make`` returns)."""

    name: str
    problem: BoxProblem
    config: Any
    init_fn: Callable[[jax.Array, BoxProblem, Any], Any]
    step_fn: Callable[..., Any]
    result_fn: Callable[[Any, BoxProblem, Any], Result]
    metrics_fn: Callable[[Any], dict[str, jax.Array]]

    def init(self, key: jax.Array) -> Any:
        """Initial state for PRNG ``key``."""
        return self.init_fn(key, self.problem, self.config)

    def step(self, state: Any) -> Any:
        """One jitted step (generation or block of iterations)."""
        return self.step_fn(state, self.problem, self.config)

    def result(self, state: Any) -> Result:
        """Host-side result of ``state``."""
        return self.result_fn(state, self.problem, self.config)

    def metrics(self, state: Any) -> dict[str, float]:
        """History fields: best_f, mean_f, n_fev, n_gev, stopped (host scalars)."""
        return host_metrics(self.metrics_fn(state))


@dataclasses.dataclass(frozen=True, eq=False)
class Method:
    """An optimizer's public functions (an :class:`Optimizer`), made by :func:`build`.

    ``ask``, ``tell`` and ``objective`` are ``None`` for a method without the ask/tell pair
    (the multistart, whose line searches evaluate inside its step).
    """

    name: str
    Config: type
    init: Callable[..., Any]
    step: Callable[..., Any]
    result: Callable[..., Result]
    metrics: Callable[[Any], dict[str, jax.Array]]
    make: Callable[..., Bound]
    run_block: Callable[..., tuple[Any, list[dict[str, Any]]]] | None = None
    run_lanes_block: Callable[..., tuple[Any, list[list[dict[str, Any]]]]] | None = None
    ask: Callable[..., tuple[Any, jax.Array]] | None = None
    tell: Callable[..., Any] | None = None
    objective: Callable[[Any, BoxProblem], BoxProblem] | None = None


def build(
    name: str,
    config_type: type,
    *,
    init: Callable[..., Any],
    result: Callable[..., Result],
    metrics: Callable[[Any], dict[str, jax.Array]],
    dynamic: Sequence[str],
    advance: Callable[..., Any] | None = None,
    ask: Callable[..., tuple[jax.Array, Any]] | None = None,
    tell: Callable[..., Any] | None = None,
    two_stage: bool = False,
    traced_phase: bool = False,
    split: Callable[[Any, BoxProblem], tuple[Any, dict[str, jax.Array]]] | None = None,
) -> Method:
    """Assemble an optimizer's public jitted functions from its private ones.

    Args:
        name: the method's name (checkpoints' ``meta.json``, :class:`Bound`).
        config_type: its ``Config``; ``None`` configs mean ``config_type()``.
        init, result: the public ``init(key, problem, config)`` and ``result(state, problem,
            config)``, used as given.
        metrics: ``metrics(state) -> dict`` of jax scalars (jitted here).
        dynamic: the ``Config`` fields passed to the jitted functions as traced scalars.
        advance: ``advance(state, hyper, problem, config[, relaxed]) -> state``, one step of a
            method without ask/tell.
        ask: ``ask(state, hyper, problem, config) -> (z, aux)``: the candidates z (pop, d) in
            scaled variables, and whatever ``tell`` needs of the sampling (a pytree); a pure
            function of the state, so ``tell`` recomputes it bit for bit.
        tell: ``tell(state, z, aux, f, hyper, problem, config[, relaxed]) -> state``, with ``f``
            (pop,) the values of z (NaN already +inf); the state's key advances here.
        two_stage: the state has a ``phase`` (0 on ``problem.relaxation``): ``advance``/``tell``
            get ``relaxed=`` and run under :func:`by_phase`. On a problem with
            :attr:`BoxProblem.staged` functions both stages share one copy of the objective:
            an ask/tell step evaluates its candidates with :meth:`BoxProblem.at_stage` before
            ``tell`` goes under :func:`by_phase`, and an ``advance`` with ``traced_phase``
            gets ``relaxed`` as a traced bool instead.
        traced_phase: ``advance`` accepts a traced ``relaxed`` on a problem with staged
            functions (see ``two_stage``).
        split: ``split(config, problem) -> (static config, hyper)``; default
            :func:`split_config` of ``dynamic`` in the problem's float dtype.

    A state whose ``stop_code`` is not 0 is returned unchanged by ``step`` and ``tell``.
    """
    if (advance is None) == (ask is None or tell is None):
        raise TypeError("build needs either advance, or both ask and tell")

    def hyperparameters(problem: BoxProblem, config: Any) -> tuple[Any, dict[str, jax.Array]]:
        config = config_type() if config is None else config
        if split is not None:
            return split(config, problem)
        return split_config(config, dynamic, problem.float_dtype)

    def phased(fn: Callable[..., Any], state: Any, hyper: Any, problem: BoxProblem, config: Any):
        if two_stage:
            return by_phase(fn, state, hyper, problem, config)
        return fn(state, hyper, problem, config)

    def one_step(state: Any, hyper: Any, problem: BoxProblem, config: Any) -> Any:
        if not two_stage:
            return advance(state, hyper, problem, config)
        if problem.staged is not None:  # staged functions come with a relaxation
            relaxed = state.phase == 0
            if traced_phase:
                return advance(state, hyper, problem, config, relaxed=relaxed)
            if ask is not None:  # one evaluation serves both stages; the update is per stage
                z, aux = ask(state, hyper, problem, config)
                f = problem.at_stage(relaxed).eval_scaled(z)

                def update(s: Any, h: Any, p: BoxProblem, c: Any, relaxed: bool) -> Any:
                    return tell(s, z, aux, f, h, p, c, relaxed=relaxed)

                return by_phase(update, state, hyper, problem, config)
        return by_phase(advance, state, hyper, problem, config)

    def unless_stopped(state: Any, update: Callable[[Any], Any]) -> Any:
        return jax.lax.cond(state.stop_code != 0, lambda s: s, update, state)

    if advance is None:

        def advance(state: Any, hyper: Any, problem: BoxProblem, config: Any, **relaxed: bool):
            z, aux = ask(state, hyper, problem, config)
            target = problem.relaxation if relaxed.get("relaxed") else problem
            return tell(state, z, aux, target.eval_scaled(z), hyper, problem, config, **relaxed)

    @problem_jit
    def fused(state: Any, hyper: Any, problem: BoxProblem, config: Any) -> Any:
        return unless_stopped(state, lambda s: one_step(s, hyper, problem, config))

    def step(state: Any, problem: BoxProblem, config: Any = None) -> Any:
        """One jitted step: a generation (ask, one batched evaluation, tell) or a block of
        iterations; a stopped state is returned unchanged."""
        static, hyper = hyperparameters(problem, config)
        return fused(state, hyper, problem=problem, config=static)

    def block(
        state: Any,
        hyper: Any,
        limit: jax.Array,
        max_evaluations: jax.Array,
        problem: BoxProblem,
        config: Any,
        block_steps: int,
    ) -> tuple[Any, jax.Array, dict[str, jax.Array]]:
        # Up to `limit` (<= block_steps) steps in one program; after each, the step's metrics go
        # into (block_steps,) buffers; the loop ends after the step that stops the optimizer or
        # reaches `max_evaluations` (n_fev + n_gev), so the state is the one of that step.
        first = metrics(state)
        buffers = {k: jnp.zeros((block_steps,), jnp.result_type(v)) for k, v in first.items()}

        def body(carry: tuple[Any, ...]) -> tuple[Any, ...]:
            i, s, _, buf = carry
            s = unless_stopped(s, lambda s: one_step(s, hyper, problem, config))
            m = metrics(s)
            buf = {k: buf[k].at[i].set(m[k]) for k in buf}
            done = m["stopped"] | (m["n_fev"] + m["n_gev"] >= max_evaluations)
            return i + 1, s, done, buf

        n, state, _, buffers = jax.lax.while_loop(
            lambda c: (c[0] < limit) & ~c[2], body, (jnp.int32(0), state, jnp.bool_(False), buffers)
        )
        return state, n, buffers

    block_jit = problem_jit(static_argnames=("problem", "config", "block_steps"))(block)

    @problem_jit(static_argnames=("problem", "config", "block_steps"))
    def lanes_block_jit(
        states: Any,
        hyper: Any,
        limits: jax.Array,
        max_evaluations: jax.Array,
        problem: BoxProblem,
        config: Any,
        block_steps: int,
    ) -> tuple[Any, jax.Array, dict[str, jax.Array]]:
        # The block of every lane at once: a lane's loop ends on its own limit and stop (vmap of
        # while_loop runs until the last lane is done, the others frozen).
        def one(state: Any, limit: jax.Array) -> tuple[Any, jax.Array, dict[str, jax.Array]]:
            return block(state, hyper, limit, max_evaluations, problem, config, block_steps)

        return jax.vmap(one)(states, limits)

    def run_block(
        state: Any,
        problem: BoxProblem,
        config: Any = None,
        *,
        limit: int,
        block_steps: int,
        max_evaluations: int | None = None,
    ) -> tuple[Any, list[dict[str, Any]]]:
        """Up to ``limit`` steps in one dispatch (one compiled program per ``block_steps``).

        Returns the state and one host record (best_f, mean_f, n_fev, n_gev, stopped) per step
        done: fewer than ``limit`` when the optimizer stopped or n_fev + n_gev reached
        ``max_evaluations``. The states are bitwise those of ``limit`` calls of ``step``.
        """
        if not 1 <= limit <= block_steps:
            raise ValueError(f"limit must be in [1, block_steps={block_steps}], got {limit}")
        static, hyper = hyperparameters(problem, config)
        cap = _INT32_MAX if max_evaluations is None else min(int(max_evaluations), _INT32_MAX)
        state, n, buffers = block_jit(
            state,
            hyper,
            jnp.int32(limit),
            jnp.int32(cap),
            problem=problem,
            config=static,
            block_steps=block_steps,
        )
        n, buffers = jax.device_get((n, buffers))  # the block's one device-to-host transfer
        return state, _host_records(buffers, int(n))

    def run_lanes_block(
        states: Any,
        problem: BoxProblem,
        config: Any = None,
        *,
        limits: Sequence[int],
        block_steps: int,
        max_evaluations: int | None = None,
    ) -> tuple[Any, list[list[dict[str, Any]]]]:
        """:func:`run_block` for a stack of states (leading axis: lanes), each lane up to its
        own ``limits[i]`` (0: frozen) steps, in one dispatch; one list of records per lane."""
        if not all(0 <= lim <= block_steps for lim in limits):
            raise ValueError(f"limits must be in [0, block_steps={block_steps}], got {limits}")
        static, hyper = hyperparameters(problem, config)
        cap = _INT32_MAX if max_evaluations is None else min(int(max_evaluations), _INT32_MAX)
        states, n, buffers = lanes_block_jit(
            states,
            hyper,
            jnp.asarray(limits, jnp.int32),
            jnp.int32(cap),
            problem=problem,
            config=static,
            block_steps=block_steps,
        )
        n, buffers = jax.device_get((n, buffers))
        records = [
            _host_records({k: v[i] for k, v in buffers.items()}, int(n[i])) for i in range(len(n))
        ]
        return states, records

    jitted_metrics = jax.jit(metrics)

    def make(problem: BoxProblem, config: Any = None) -> Bound:
        """Bind ``problem`` and ``config``: ``opt.init(key)``, ``opt.step(state)``, ..."""
        config = config_type() if config is None else config
        return Bound(name, problem, config, init, step, result, jitted_metrics)

    functions = {
        "step": step,
        "make": make,
        "run_block": run_block,
        "run_lanes_block": run_lanes_block,
    }
    if ask is not None:
        functions.update(_ask_tell(ask, tell, hyperparameters, phased, unless_stopped, two_stage))
    return Method(
        name=name,
        Config=config_type,
        init=init,
        result=result,
        metrics=jitted_metrics,
        **functions,
    )


def _ask_tell(
    ask: Callable[..., Any],
    tell: Callable[..., Any],
    hyperparameters: Callable[..., Any],
    phased: Callable[..., Any],
    unless_stopped: Callable[..., Any],
    two_stage: bool,
) -> dict[str, Callable[..., Any]]:
    """The public ``ask``, ``tell`` and ``objective`` of :func:`build`."""

    @problem_jit
    def ask_jit(state: Any, hyper: Any, problem: BoxProblem, config: Any) -> jax.Array:
        return problem.to_original(ask(state, hyper, problem, config)[0])

    @problem_jit
    def tell_jit(
        state: Any, values: jax.Array, hyper: Any, problem: BoxProblem, config: Any
    ) -> Any:
        z, aux = ask(state, hyper, problem, config)
        f = clean_values(values, z)

        def update(s: Any, hyper: Any, problem: BoxProblem, config: Any, **relaxed: bool) -> Any:
            return tell(s, z, aux, f, hyper, problem, config, **relaxed)

        return unless_stopped(state, lambda s: phased(update, s, hyper, problem, config))

    def ask_public(state: Any, problem: BoxProblem, config: Any = None) -> tuple[Any, jax.Array]:
        """The next candidates x (pop, d), ORIGINAL variables, in the problem's float dtype.

        Evaluate them with ``objective(state, problem).fun`` (or an equivalent non-JAX
        function) and pass the values to ``tell``. The returned state is ``state`` itself: the
        candidates are a pure function of it, and ``tell`` derives the same scaled points.
        """
        static, hyper = hyperparameters(problem, config)
        return state, ask_jit(state, hyper, problem=problem, config=static)

    def tell_public(
        state: Any, candidates: Any, values: Any, problem: BoxProblem, config: Any = None
    ) -> Any:
        """The state after a generation whose candidates (pop, d) have objective ``values``.

        ``state`` and ``candidates`` are those of ``ask``; ``values`` (pop,) are of
        ``objective(state, problem)`` (NaN is taken as +inf). A stopped state is returned
        unchanged. The update uses the exact scaled points, not ``candidates * scale``.
        """
        static, hyper = hyperparameters(problem, config)
        pop = np.shape(values)
        want = (pop[0] if pop else -1, problem.dim)
        if len(pop) != 1 or np.shape(candidates) != want:
            raise ValueError(
                f"tell needs candidates (pop, {problem.dim}) and values (pop,) as ask gave; got "
                f"{np.shape(candidates)} and {pop}"
            )
        return tell_jit(state, values, hyper, problem=problem, config=static)

    def objective(state: Any, problem: BoxProblem) -> BoxProblem:
        """The problem whose ``fun`` gives ``tell``'s values: ``problem.relaxation`` while a
        two-stage run is on it (``state.phase == 0``), else ``problem`` (host-side)."""
        if two_stage and problem.relaxation is not None and int(state.phase) == 0:
            return problem.relaxation
        return problem

    return {"ask": ask_public, "tell": tell_public, "objective": objective}


def as_raw_key(key: jax.Array) -> jax.Array:
    """Return a raw uint32 key array (typed keys are converted), so states save to npz."""
    key = jnp.asarray(key)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    if key.dtype != jnp.uint32 or key.shape != (2,):
        raise ValueError(f"key must be a PRNG key, got dtype {key.dtype} shape {key.shape}")
    return key


def save_state(
    path: str | os.PathLike[str], state: Any, meta: Mapping[str, Any] | None = None
) -> None:
    """Write the pytree ``state`` (and a JSON ``meta``) to one ``.npz`` file, atomically.

    The state and its meta are one file, so a kill leaves the old checkpoint or the new one,
    never parts of both. ``meta`` is strict JSON (non-finite numbers as null).
    """
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]
    arrays = {f"leaf_{i:04d}": np.asarray(v) for i, (_, v) in enumerate(leaves)}
    arrays["__paths__"] = np.array([jax.tree_util.keystr(p) for p, _ in leaves])
    if meta is not None:
        arrays["__meta__"] = np.array(dumps_strict(meta))
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_bytes_atomic(path, buffer.getvalue())


def _open_npz(path: str | os.PathLike[str]) -> Any:
    try:
        return np.load(os.fspath(path))
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(
            f"checkpoint {path} is corrupt or truncated ({type(err).__name__}: {err}); "
            "remove it to start over"
        ) from None


def read_state_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The meta saved with a state by :func:`save_state` ({} if none); ValueError if corrupt."""
    with _open_npz(path) as data:
        try:
            if "__meta__" not in data.files:
                return {}
            meta = json.loads(str(data["__meta__"]))
        except (ValueError, zipfile.BadZipFile, EOFError, OSError) as err:
            raise ValueError(f"checkpoint {path} is corrupt ({err})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"checkpoint {path} is corrupt: its meta is not a JSON object")  # noqa: TRY004
    return meta


def load_state(path: str | os.PathLike[str], like_state: T) -> T:
    """Read a state written by :func:`save_state`; ``like_state`` gives structure, shapes, dtypes."""
    like_leaves = jax.tree_util.tree_flatten_with_path(like_state)[0]
    with _open_npz(path) as data:
        try:
            paths = [str(p) for p in data["__paths__"]]
            want = [jax.tree_util.keystr(p) for p, _ in like_leaves]
            if paths != want:
                raise ValueError(f"checkpoint {path} has fields {paths}, expected {want}")
            out = []
            for i, (p, like) in enumerate(like_leaves):
                arr = data[f"leaf_{i:04d}"]
                like = np.asarray(like)
                if arr.shape != like.shape or arr.dtype != like.dtype:
                    raise ValueError(
                        f"checkpoint {path} field {jax.tree_util.keystr(p)}: got "
                        f"{arr.dtype}{arr.shape}, expected {like.dtype}{like.shape}"
                    )
                out.append(jnp.asarray(arr))
        except (KeyError, zipfile.BadZipFile, EOFError, OSError) as err:
            raise ValueError(f"checkpoint {path} is corrupt or truncated ({err})") from None
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like_state), out)


def _block_runner(
    opt: Optimizer, problem: BoxProblem, config: Any, block_steps: int, cap: int | None
) -> Callable[[Any, int], tuple[Any, list[dict[str, Any]]]]:
    """``advance(state, limit) -> (state, records)``: the optimizer's ``run_block`` (made by
    :func:`build`), or one ``step`` per dispatch for an optimizer without it."""
    run_block = getattr(opt, "run_block", None)
    if run_block is not None:

        def advance_block(state: Any, limit: int) -> tuple[Any, list[dict[str, Any]]]:
            return run_block(
                state, problem, config, limit=limit, block_steps=block_steps, max_evaluations=cap
            )

        return advance_block

    def advance(state: Any, limit: int) -> tuple[Any, list[dict[str, Any]]]:
        records = []
        for _ in range(limit):
            state = opt.step(state, problem, config)
            records.append(host_metrics(opt.metrics(state)))
            if records[-1]["stopped"] or (
                cap is not None and records[-1]["n_fev"] + records[-1]["n_gev"] >= cap
            ):
                break
        return state, records

    return advance


@dataclasses.dataclass(frozen=True)
class RunOutput:
    """What :func:`run` returns.

    Attributes:
        result: the optimizer's :class:`Result` for the final state.
        state: the final state (a pytree).
        history: per step arrays ``step``, ``best_f``, ``mean_f``, ``n_fev``, ``n_gev``,
            ``wall_s`` (seconds since the run, or the first of its resumed parts, began).
        stop: "optimizer" (own criterion), "max_steps", "max_evaluations" or "callback".
    """

    result: Result
    state: Any
    history: dict[str, np.ndarray]
    stop: str


_HISTORY_FIELDS = ("step", "best_f", "mean_f", "n_fev", "n_gev", "wall_s")


# One file holds a checkpoint: the state, the run's identity, the step and the history.
CHECKPOINT_FILE = "checkpoint.npz"
_LEGACY_FILES = ("state.npz", "meta.json", "history.json")  # folders written before it


def _history_from_json(history: Any, where: str) -> dict[str, list]:
    """History as stored (strict JSON: +inf best/mean values as null) back to numbers."""
    if not isinstance(history, dict) or any(
        not isinstance(history.get(k), list) for k in _HISTORY_FIELDS
    ):
        raise ValueError(f"checkpoint {where} is corrupt: its history lacks {_HISTORY_FIELDS}")
    lengths = {len(history[k]) for k in _HISTORY_FIELDS}
    if len(lengths) != 1:
        raise ValueError(f"checkpoint {where} is corrupt: history fields of unequal length")
    return {
        k: [math.inf if v is None else v for v in history[k]]
        if k in ("best_f", "mean_f")
        else list(history[k])
        for k in _HISTORY_FIELDS
    }


def read_checkpoint(checkpoint_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The meta of the checkpoint in a folder (identity, ``step``, ``history``, ``extra``), or None.

    Raises ``ValueError`` naming the file when the checkpoint is corrupt or inconsistent.
    """
    ckpt = os.fspath(checkpoint_dir)
    path = os.path.join(ckpt, CHECKPOINT_FILE)
    if os.path.exists(path):
        meta = read_state_meta(path)
        where = path
    elif os.path.exists(os.path.join(ckpt, _LEGACY_FILES[0])):
        meta = read_json(os.path.join(ckpt, "meta.json"))
        meta["history"] = read_json(os.path.join(ckpt, "history.json"))
        where = os.path.join(ckpt, _LEGACY_FILES[0])
    else:
        return None
    step = meta.get("step")
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise ValueError(f"checkpoint {where} is corrupt: step {step!r}")
    meta["history"] = _history_from_json(meta.get("history"), where)
    if len(meta["history"]["step"]) != step:
        raise ValueError(
            f"checkpoint {where} is inconsistent: state at step {step}, history of "
            f"{len(meta['history']['step'])} steps (a kill between its files); remove the "
            "checkpoint folder to start over"
        )
    meta.setdefault("extra", {})
    meta["path"] = where
    return meta


def run(
    opt: Optimizer,
    key: jax.Array,
    problem: BoxProblem,
    config: Any = None,
    *,
    max_steps: int,
    callback: Callable[[int, Any, dict[str, float]], bool | None] | None = None,
    checkpoint_dir: str | os.PathLike[str] | None = None,
    checkpoint_every: int = 0,
    checkpoint_seconds: float | None = None,
    checkpoint_extra: Callable[[], dict[str, Any]] | None = None,
    on_checkpoint: Callable[[dict[str, list]], None] | None = None,
    block_steps: int = 1,
    max_evaluations: int | None = None,
) -> RunOutput:
    """Drive an :class:`Optimizer` for up to ``max_steps`` steps.

    Args:
        opt: an optimizer module (``ga``, ``cmaes``, ``multistart``) or a :class:`Method`.
        key: PRNG key (raw uint32 or typed).
        problem: the :class:`BoxProblem`.
        config: the module's ``Config``; ``None`` uses its defaults.
        max_steps: total number of steps, counting steps done before a resume.
        callback: ``callback(step, state, record)`` after each step; returning ``True`` stops.
            With ``block_steps > 1`` it is called for each step of a block once the block is
            done, with the state at the block's end (the records are per step).
        checkpoint_dir: if given, the state and history are saved there every
            ``checkpoint_every`` steps and at the end, and a run finds its checkpoint there and
            resumes from it. A resumed run gives bit-identical states to an uninterrupted run.
        checkpoint_every: save every k steps (0: only at the end).
        checkpoint_seconds: also save at the end of a block once this many seconds have passed
            since the last save (or the run's start); None: no such saves. Where steps take
            milliseconds (a GPU) a save every few steps would cost more than the steps.
        checkpoint_extra: ``() -> dict`` of JSON data saved in each checkpoint (its ``extra``,
            read back by :func:`read_checkpoint`), e.g. the caller's wall time so far.
        on_checkpoint: called with the history after each checkpoint is saved.
        block_steps: steps per dispatch: up to this many steps run in one compiled program
            (a ``while_loop`` that ends on the optimizer's own stop or on ``max_evaluations``),
            with one device-to-host transfer of the block's metrics. Blocks end at checkpoint
            steps and at ``max_steps``, so checkpoints, histories and states are bitwise those
            of one step per dispatch (``block_steps=1``); ``wall_s`` is the time at the end of
            each step's block. A callback that stops the run inside a block has the block
            redone up to its step (the run is deterministic).
        max_evaluations: stop after the first step at which n_fev + n_gev reaches this
            (checked on the device, inside a block); None: no cap.

    A checkpoint is the single file ``checkpoint.npz`` (state, identity, step and history), so
    a kill at any point leaves a consistent one; a corrupt one is refused with its name.

    Returns:
        :class:`RunOutput`; stops early when the optimizer's own criterion fires.
    """
    _check_run_arguments(max_steps, block_steps, checkpoint_seconds, max_evaluations)
    check_range("checkpoint_every", checkpoint_every, 0, None, integer=True)
    config = opt.Config() if config is None else config
    state = opt.init(key, problem, config)
    history: dict[str, list[float]] = {k: [] for k in _HISTORY_FIELDS}
    start, wall0 = 0, 0.0
    meta = _run_meta(opt, config, problem, key)
    ckpt = None if checkpoint_dir is None else os.fspath(checkpoint_dir)
    if ckpt is not None:
        os.makedirs(ckpt, exist_ok=True)
        stale = os.path.join(ckpt, CHECKPOINT_FILE + TMP_SUFFIX)
        if os.path.exists(stale):  # a killed save's half-written temp file
            os.remove(stale)
        saved = read_checkpoint(ckpt)
        if saved is not None:
            old = {k: saved.get(k) for k in meta}
            if old != meta:
                raise ValueError(f"checkpoint in {ckpt} is for {old}, not for {meta}")
            state = load_state(saved["path"], state)
            history = saved["history"]
            start = saved["step"]
            wall0 = history["wall_s"][-1] if history["wall_s"] else 0.0

    last_save = time.perf_counter()

    def save(step: int) -> None:
        nonlocal last_save
        last_save = time.perf_counter()
        if ckpt is not None:
            _save_checkpoint(ckpt, state, meta, step, history, checkpoint_extra, on_checkpoint)

    advance = _block_runner(opt, problem, config, block_steps, max_evaluations)
    cap = math.inf if max_evaluations is None else max_evaluations
    t0 = time.perf_counter()
    stop = "max_steps"
    step = start
    if start > 0 and host_metrics(opt.metrics(state))["stopped"]:
        stop = "optimizer"
    else:
        while step < max_steps and stop == "max_steps":
            limit = min(block_steps, max_steps - step)
            if checkpoint_every:  # a block ends at each checkpoint step
                limit = min(limit, checkpoint_every - step % checkpoint_every)
            block_start = state
            state, records = advance(state, limit)
            wall = wall0 + time.perf_counter() - t0
            due = checkpoint_seconds is not None and (
                time.perf_counter() - last_save >= checkpoint_seconds
            )
            for j, metrics in enumerate(records):
                step += 1
                record, stopped = _record_step(history, step, metrics, wall)
                if j + 1 == len(records) and (
                    due or (checkpoint_every and step % checkpoint_every == 0)
                ):
                    save(step)  # only ever a block's last step
                if callback is not None and callback(step, state, record):
                    stop = "callback"
                    if j + 1 < len(records):  # redo the block up to this step
                        state, _ = advance(block_start, j + 1)
                    break
                if stopped:
                    stop = "optimizer"
                    break
                if record["n_fev"] + record["n_gev"] >= cap:
                    stop = "max_evaluations"
                    break
    save(step)
    return RunOutput(
        result=opt.result(state, problem, config),
        state=state,
        history=_history_arrays(history),
        stop=stop,
    )


def _history_arrays(history: Mapping[str, list]) -> dict[str, np.ndarray]:
    """A run's history lists as :class:`RunOutput` arrays (counts int64, values float64)."""
    return {
        k: np.asarray(v, dtype=np.int64 if k in ("step", "n_fev", "n_gev") else np.float64)
        for k, v in history.items()
    }


def _check_run_arguments(
    max_steps: int, block_steps: int, checkpoint_seconds: float | None, max_evaluations: int | None
) -> None:
    """The checks of :func:`run`'s and :func:`run_lanes`'s shared arguments."""
    check_range("max_steps", max_steps, 0, None, integer=True)
    if checkpoint_seconds is not None:
        check_range("checkpoint_seconds", checkpoint_seconds, 0.0, None)
    check_range("block_steps", block_steps, 1, None, integer=True)
    if max_evaluations is not None:
        check_range("max_evaluations", max_evaluations, 1, None, integer=True)


def _run_meta(opt: Optimizer, config: Any, problem: BoxProblem, key: jax.Array) -> dict[str, Any]:
    """A run's identity in its checkpoint, which a resume must match."""
    return {
        "optimizer": opt.name,
        "config": repr(config),
        "dim": problem.dim,
        "key": np.asarray(as_raw_key(key)).tolist(),
    }


def _save_checkpoint(
    ckpt: str,
    state: Any,
    meta: dict[str, Any],
    step: int,
    history: dict[str, list],
    extra: Callable[[], dict[str, Any]] | None,
    on_checkpoint: Callable[[dict[str, list]], None] | None,
) -> None:
    """Write a run's one checkpoint file (state, identity, step, history, ``extra()``)."""
    record = {**meta, "step": step, "history": history, "extra": {} if extra is None else extra()}
    save_state(os.path.join(ckpt, CHECKPOINT_FILE), state, record)
    for name in _LEGACY_FILES:  # superseded by the file just written
        if os.path.exists(os.path.join(ckpt, name)):
            os.remove(os.path.join(ckpt, name))
    if on_checkpoint is not None:
        on_checkpoint(history)


def _record_step(
    history: dict[str, list], step: int, metrics: dict[str, Any], wall: float
) -> tuple[dict[str, Any], bool]:
    """Append one step's host metrics to a run's history: its record, and whether it stopped."""
    stopped = metrics.pop("stopped")
    record = {"step": step, **metrics, "wall_s": wall}
    for k in _HISTORY_FIELDS:
        history[k].append(record[k])
    return record, stopped


def run_lanes(
    opt: Optimizer,
    keys: Sequence[jax.Array],
    problem: BoxProblem,
    config: Any = None,
    *,
    max_steps: int,
    checkpoint_dirs: Sequence[str | os.PathLike[str] | None] | None = None,
    checkpoint_seconds: float | None = None,
    checkpoint_extras: Sequence[Callable[[], dict[str, Any]] | None] | None = None,
    on_checkpoints: Sequence[Callable[[dict[str, list]], None] | None] | None = None,
    block_steps: int = DEFAULT_BLOCK_STEPS,
    max_evaluations: int | None = None,
) -> list[RunOutput]:
    """Independent runs of one optimizer on one problem, one per key, as lanes of one program.

    What :func:`run` does for each key (no callback, no ``checkpoint_every``; ``checkpoint_*``
    per lane), with every lane's block in one dispatch (``jax.vmap`` of the block's loop): on a
    GPU the runs then cost about one run's latency instead of the sum of theirs. Each lane is the
    same run as alone up to the floating-point rounding of the batched program (on XLA:CPU the
    batched reductions round differently in the last bits, so a lane follows its own path from
    there). A lane's checkpoint is :func:`run`'s, so an interrupted lane resumes alone. The
    lanes start fresh: a checkpoint already in one of ``checkpoint_dirs`` is refused.
    """
    n = len(keys)
    if n < 1:
        raise ValueError("run_lanes needs at least one key")
    _check_run_arguments(max_steps, block_steps, checkpoint_seconds, max_evaluations)
    if getattr(opt, "run_lanes_block", None) is None:
        raise TypeError(f"{getattr(opt, 'name', opt)!r} has no lanes block (made by build)")
    dirs = [None if d is None else os.fspath(d) for d in (checkpoint_dirs or [None] * n)]
    extras = list(checkpoint_extras or [None] * n)
    hooks = list(on_checkpoints or [None] * n)
    if not len(dirs) == len(extras) == len(hooks) == n:
        raise ValueError(f"checkpoint_dirs, checkpoint_extras and on_checkpoints need {n} entries")
    config = opt.Config() if config is None else config
    for d in dirs:
        if d is not None and read_checkpoint(d) is not None:
            raise ValueError(f"{d} holds a checkpoint: resume that run with run(), not as a lane")
    stacked = _stack(*(opt.init(key, problem, config) for key in keys))
    metas = [_run_meta(opt, config, problem, key) for key in keys]
    histories: list[dict[str, list]] = [{k: [] for k in _HISTORY_FIELDS} for _ in keys]
    steps, stops = [0] * n, [None] * n
    cap = math.inf if max_evaluations is None else max_evaluations

    unstacked: list[Any] = []  # the current stack's lanes apart (one program), once asked for

    def lane(i: int) -> Any:
        if not unstacked:
            unstacked.extend(_unstack(stacked))
        return unstacked[i]

    def save(i: int) -> None:
        last_save[i] = time.perf_counter()
        if dirs[i] is not None:
            os.makedirs(dirs[i], exist_ok=True)
            _save_checkpoint(
                dirs[i], lane(i), metas[i], steps[i], histories[i], extras[i], hooks[i]
            )

    t0 = time.perf_counter()
    last_save = [t0] * n
    while any(stop is None for stop in stops):
        limits = [
            min(block_steps, max_steps - steps[i]) if stops[i] is None else 0 for i in range(n)
        ]
        stacked, records = opt.run_lanes_block(
            stacked,
            problem,
            config,
            limits=limits,
            block_steps=block_steps,
            max_evaluations=max_evaluations,
        )
        unstacked.clear()
        wall = time.perf_counter() - t0
        for i in range(n):
            if stops[i] is not None:
                continue
            for metrics in records[i]:
                steps[i] += 1
                record, stopped = _record_step(histories[i], steps[i], metrics, wall)
                if stopped:
                    stops[i] = "optimizer"
                elif record["n_fev"] + record["n_gev"] >= cap:
                    stops[i] = "max_evaluations"
            if stops[i] is None and steps[i] >= max_steps:
                stops[i] = "max_steps"
            due = checkpoint_seconds is not None and (
                time.perf_counter() - last_save[i] >= checkpoint_seconds
            )
            if stops[i] is None and due:
                save(i)
    outputs = []
    for i in range(n):
        save(i)
        state = lane(i)
        outputs.append(
            RunOutput(
                result=opt.result(state, problem, config),
                state=state,
                history=_history_arrays(histories[i]),
                stop=stops[i],
            )
        )
    return outputs


@jax.jit
def _stack(*states: Any) -> Any:
    """States of one structure stacked along a new leading (lanes) axis, in one program."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *states)


@jax.jit
def _unstack(stacked: Any) -> list[Any]:
    """The lanes' states of a stack, in one program."""
    n = jax.tree_util.tree_leaves(stacked)[0].shape[0]
    return [jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], stacked) for i in range(n)]
