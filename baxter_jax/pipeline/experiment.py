"""Experiment configs: what `baxter-jax reproduce` and `baxter-jax run FILE` compute, as data.

A config is a frozen :class:`Experiment` of small tables, read from TOML (``experiments/*.toml``)
with :func:`load`, validated on construction (unknown keys, wrong types and out-of-range values
raise ``ValueError`` naming the key), and written back next to the results (:func:`to_toml`) so
that a results folder can be re-run exactly. The defaults are the study's reproduction
(``experiments/reproduce.toml`` spells them out)::

    name = "reproduce"
    [task]          # the move: start/end angles (deg), t_f (s), samples, spring, energy measure
    [numerics]      # inverse-dynamics backend and dtype of the optimizations and sensitivities
    [optimize]      # presets x methods x seeds, budget, penalty weight; [optimize.ga] etc.
                    # override fields of each method's Config
    [sensitivity]   # presets, gradient (DGSM) and Sobol' sample sizes, bootstrap resamples
    [stepsize]      # presets, finite-difference steps, starts and iterations
    [export]        # rate of the exported trajectory CSVs (Hz)
    [simulation]    # the experiment in MuJoCo: controllers, physics step, clearance sweep
    [identify]      # which model explains the study's numbers: families, multistart, budgets

A stage whose ``presets`` list is empty is skipped. :meth:`Experiment.quick` gives the same
pipeline on small budgets (``--quick``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from baxter_jax import params
from baxter_jax.energy import ENERGY_MEASURES, Task
from baxter_jax.physics.control import CONTROLLERS, DEFAULT_CONTROLLER
from baxter_jax.physics.dynamics import BACKENDS
from baxter_jax.problem import PRESETS
from baxter_jax.studies.identify import FAMILIES
from baxter_jax.studies.optimization import METHODS as OPTIMIZERS
from baxter_jax.studies.optimization import optimizer_config
from baxter_jax.studies.stepsize import DEFAULT_STEPS, stepsize_config

METHODS = tuple(OPTIMIZERS)

__all__ = [
    "Experiment",
    "ExportConfig",
    "IdentifyConfig",
    "NumericsConfig",
    "OptimizeConfig",
    "SensitivityConfig",
    "StepsizeConfig",
    "TaskConfig",
    "from_dict",
    "load",
    "to_toml",
]


def _fail(where: str, message: str) -> ValueError:
    return ValueError(f"config: {where}: {message}")


def _number(where: str, value: Any, low: float | None = None, *, integer: bool = False) -> Any:
    kind = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kind) or not math.isfinite(value):
        raise _fail(where, f"expected {'an integer' if integer else 'a number'}, got {value!r}")
    if low is not None and value < low:
        raise _fail(where, f"must be >= {low}, got {value!r}")
    return int(value) if integer else float(value)


def _choices(where: str, values: Any, allowed: tuple[str, ...], *, empty: bool = True) -> tuple:
    if isinstance(values, str) or not isinstance(values, (list, tuple)):
        raise _fail(where, f"expected a list of names from {list(allowed)}, got {values!r}")
    bad = [v for v in values if v not in allowed]
    if bad:
        raise _fail(where, f"unknown {bad}; expected some of {list(allowed)}")
    if len(set(values)) != len(values):
        raise _fail(where, f"repeated names in {list(values)}")
    if not values and not empty:
        raise _fail(where, "needs at least one entry")
    return tuple(values)


def _numbers(where: str, values: Any, low: float | None = None, *, integer: bool = False) -> tuple:
    if not isinstance(values, (list, tuple)):
        raise _fail(where, f"expected a list of numbers, got {values!r}")
    return tuple(_number(f"{where}[{i}]", v, low, integer=integer) for i, v in enumerate(values))


@dataclasses.dataclass(frozen=True)
class TaskConfig(Task):
    """The move (a :class:`~baxter_jax.energy.Task`) plus the spring k (N/m) and energy measure."""

    spring_stiffness_N_m: float = params.SPRING_STIFFNESS_N_M
    energy_measure: str = "abs"

    def __post_init__(self) -> None:
        for name in ("start_deg", "end_deg"):
            values = _numbers(f"task.{name}", getattr(self, name))
            if len(values) != params.N_JOINTS:
                raise _fail(f"task.{name}", f"needs {params.N_JOINTS} angles, got {len(values)}")
            object.__setattr__(self, name, values)
        object.__setattr__(self, "t_final_s", _number("task.t_final_s", self.t_final_s))
        object.__setattr__(
            self, "n_samples", _number("task.n_samples", self.n_samples, 2, integer=True)
        )
        k = _number("task.spring_stiffness_N_m", self.spring_stiffness_N_m, 0.0)
        object.__setattr__(self, "spring_stiffness_N_m", k)
        if self.energy_measure not in ENERGY_MEASURES:
            raise _fail(
                "task.energy_measure",
                f"expected one of {list(ENERGY_MEASURES)}, got {self.energy_measure!r}",
            )
        try:
            super().__post_init__()
        except ValueError as err:
            raise _fail("task", str(err)) from None


@dataclasses.dataclass(frozen=True)
class NumericsConfig:
    """Backend and dtype of the optimizations and sensitivities (the report re-evaluates in f64)."""

    backend: str = "rnea"
    dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise _fail(
                "numerics.backend", f"expected one of {list(BACKENDS)}, got {self.backend!r}"
            )
        if self.dtype not in ("float32", "float64"):
            raise _fail("numerics.dtype", f"expected 'float32' or 'float64', got {self.dtype!r}")


@dataclasses.dataclass(frozen=True)
class OptimizeConfig:
    """Presets x methods x seeds; ``budget`` (evaluations) None = each method's default.

    ``lanes``: run the GA's and CMA-ES's fresh seeds of a preset as lanes of one program (off:
    one at a time, each bitwise as alone on the CPU; docs/numerics.md says when lanes pay).
    ``ga``, ``cmaes``, ``multistart``: overrides of that method's ``Config`` fields.
    """

    presets: tuple[str, ...] = PRESETS
    methods: tuple[str, ...] = METHODS
    seeds: tuple[int, ...] = (0, 1, 2)
    budget: int | None = None
    penalty_weight_J: float = 100.0
    lanes: bool = False
    ga: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    cmaes: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    multistart: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "presets", _choices("optimize.presets", self.presets, PRESETS))
        object.__setattr__(
            self, "methods", _choices("optimize.methods", self.methods, METHODS, empty=False)
        )
        seeds = _numbers("optimize.seeds", self.seeds, 0, integer=True)
        if not seeds or len(set(seeds)) != len(seeds):
            raise _fail("optimize.seeds", f"needs distinct seeds, got {list(seeds)}")
        object.__setattr__(self, "seeds", seeds)
        if self.budget is not None:
            object.__setattr__(
                self, "budget", _number("optimize.budget", self.budget, 1, integer=True)
            )
        w = _number("optimize.penalty_weight_J", self.penalty_weight_J)
        if w <= 0:
            raise _fail("optimize.penalty_weight_J", f"must be > 0 J, got {w}")
        object.__setattr__(self, "penalty_weight_J", w)
        if not isinstance(self.lanes, bool):
            raise _fail("optimize.lanes", f"expected true or false, got {self.lanes!r}")
        for method in METHODS:
            options = getattr(self, method)
            if not isinstance(options, Mapping):
                raise _fail(f"optimize.{method}", f"expected a table of options, got {options!r}")
            try:
                optimizer_config(method, self.budget, dict(options))
            except (ValueError, TypeError) as err:
                raise _fail(f"optimize.{method}", str(err)) from None
            object.__setattr__(self, method, dict(options))


@dataclasses.dataclass(frozen=True)
class SensitivityConfig:
    """Exact-gradient DGSM (N gradients) and Sobol' indices (N (d + 2) evaluations) per preset.

    The energy is sampled over the preset's box; 'strict' has the box of 'paper' (its
    constraints are reported beside the Sobol' indices), so the default leaves it out.
    """

    presets: tuple[str, ...] = ("paper", "paper-t5")
    gradient_samples: int = 1024
    sobol_samples: int = 1024
    sampling: str = "sobol"
    n_bootstrap: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "presets", _choices("sensitivity.presets", self.presets, PRESETS))
        for name in ("gradient_samples", "sobol_samples"):
            object.__setattr__(
                self, name, _number(f"sensitivity.{name}", getattr(self, name), 2, integer=True)
            )
        if self.sampling not in ("sobol", "uniform"):
            raise _fail(
                "sensitivity.sampling", f"expected 'sobol' or 'uniform', got {self.sampling!r}"
            )
        object.__setattr__(
            self,
            "n_bootstrap",
            _number("sensitivity.n_bootstrap", self.n_bootstrap, 1, integer=True),
        )
        object.__setattr__(self, "seed", _number("sensitivity.seed", self.seed, 0, integer=True))


@dataclasses.dataclass(frozen=True)
class StepsizeConfig:
    """The finite-difference step-size study (float64) per preset; ``options``: multistart fields.

    16 starts (the `baxter-jax stepsize` command's default is 32): the study's question is how the
    step changes one solver's iterations and optimum, and 16 lanes answer it at half the CPU time
    (the stage was 1 110 s of a 2 541 s 2-core CPU reproduction with 32).
    """

    presets: tuple[str, ...] = PRESETS
    steps: tuple[float, ...] = DEFAULT_STEPS
    n_starts: int = 16
    max_iterations: int = 200
    seed: int = 0
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "presets", _choices("stepsize.presets", self.presets, PRESETS))
        steps = _numbers("stepsize.steps", self.steps)
        if not steps or not all(0 < h < 1 for h in steps):
            raise _fail("stepsize.steps", f"needs steps in (0, 1), got {list(steps)}")
        object.__setattr__(self, "steps", steps)
        object.__setattr__(
            self, "n_starts", _number("stepsize.n_starts", self.n_starts, 1, integer=True)
        )
        object.__setattr__(
            self,
            "max_iterations",
            _number("stepsize.max_iterations", self.max_iterations, 1, integer=True),
        )
        object.__setattr__(self, "seed", _number("stepsize.seed", self.seed, 0, integer=True))
        if not isinstance(self.options, Mapping):
            raise _fail("stepsize.options", f"expected a table, got {self.options!r}")
        try:  # every option checked now, not when the stage starts
            stepsize_config(self.n_starts, self.max_iterations, dict(self.options))
        except (ValueError, TypeError) as err:
            raise _fail("stepsize.options", str(err)) from None
        object.__setattr__(self, "options", dict(self.options))


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """Exported trajectories: CSV sample rate (Hz)."""

    rate_hz: float = 100.0

    def __post_init__(self) -> None:
        rate = _number("export.rate_hz", self.rate_hz)
        if rate <= 0:
            raise _fail("export.rate_hz", f"must be > 0 Hz, got {rate}")
        object.__setattr__(self, "rate_hz", rate)


@dataclasses.dataclass(frozen=True)
class SimulationConfig:
    """The experiment in simulation (docs/simulation.md): the nominal, the study's Table 5 sets and
    the best optimum of each preset executed under Baxter's PD loop in MuJoCo.

    ``controllers``: every one is run (the report's default is pd-gravity); ``dt_s``: physics step
    (s); ``clearances_m``: the target object's clearance sweep (m); ``fit_nominal``: fit S-curves
    to the PD loop's rate-limited steps (Table 4 analogue); ``run``: false skips the stage.
    """

    controllers: tuple[str, ...] = CONTROLLERS
    dt_s: float = params.SIM_TIMESTEP_S
    clearances_m: tuple[float, ...] = params.CLEARANCE_SWEEP_M
    fit_nominal: bool = True
    run: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "controllers",
            _choices("simulation.controllers", self.controllers, CONTROLLERS, empty=False),
        )
        if DEFAULT_CONTROLLER not in self.controllers:
            raise _fail(
                "simulation.controllers",
                f"must include {DEFAULT_CONTROLLER!r}, the report's default (Baxter's own loop)",
            )
        dt = _number("simulation.dt_s", self.dt_s)
        if not 0 < dt <= 0.01:
            raise _fail("simulation.dt_s", f"must be in (0, 0.01] s, got {dt}")
        object.__setattr__(self, "dt_s", dt)
        clearances = _numbers("simulation.clearances_m", self.clearances_m, 0.0)
        if not clearances:
            raise _fail("simulation.clearances_m", "needs at least one clearance")
        object.__setattr__(self, "clearances_m", clearances)
        for name in ("fit_nominal", "run"):
            if not isinstance(getattr(self, name), bool):
                raise _fail(
                    f"simulation.{name}", f"expected true or false, got {getattr(self, name)!r}"
                )


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """Which model explains the study's numbers (docs/identification.md), on the study's move.

    ``families``: the parameter families identified from the study's three energies
    (``n_starts`` Levenberg-Marquardt starts of ``n_iterations`` each, ``seed``);
    ``stationarity_weight``, ``s0_weight``: the optional second-derivative terms (0: only
    reported; they compile for minutes on a CPU); ``sobol_n``: Sobol' base rows of the results'
    sensitivity to the 43 parameters (N (43 + 2) models; 0 skips it, the local derivatives too);
    ``headline``: re-run the study's headline results (Table 5 savings, the optimum of CMA-ES
    with the ``[optimize]`` budget and ``[optimize.cmaes]`` options on ``headline_presets``, the
    coefficients' Sobol' ranking from ``headline_sobol_n`` base rows) in ours and the identified
    models; ``run``: false skips the stage.
    """

    families: tuple[str, ...] = tuple(FAMILIES)
    n_starts: int = 4
    n_iterations: int = 40
    seed: int = 0
    stationarity_weight: float = 0.0
    s0_weight: float = 0.0
    sobol_n: int = 64
    headline: bool = True
    headline_presets: tuple[str, ...] = ("paper-t5",)
    headline_sobol_n: int = 64
    run: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "families",
            _choices("identify.families", self.families, tuple(FAMILIES), empty=False),
        )
        for name, low in (("n_starts", 1), ("n_iterations", 1), ("seed", 0), ("sobol_n", 0)):
            value = _number(f"identify.{name}", getattr(self, name), low, integer=True)
            object.__setattr__(self, name, value)
        if self.sobol_n == 1:
            raise _fail("identify.sobol_n", "needs 0 (skip) or at least 2 base rows, got 1")
        for name in ("stationarity_weight", "s0_weight"):
            object.__setattr__(self, name, _number(f"identify.{name}", getattr(self, name), 0.0))
        object.__setattr__(
            self,
            "headline_presets",
            _choices("identify.headline_presets", self.headline_presets, PRESETS, empty=False),
        )
        value = _number("identify.headline_sobol_n", self.headline_sobol_n, 0, integer=True)
        if value == 1:
            raise _fail("identify.headline_sobol_n", "needs 0 (skip) or at least 2, got 1")
        object.__setattr__(self, "headline_sobol_n", value)
        for name in ("headline", "run"):
            if not isinstance(getattr(self, name), bool):
                raise _fail(
                    f"identify.{name}", f"expected true or false, got {getattr(self, name)!r}"
                )


TABLES: dict[str, type] = {
    "task": TaskConfig,
    "numerics": NumericsConfig,
    "optimize": OptimizeConfig,
    "sensitivity": SensitivityConfig,
    "stepsize": StepsizeConfig,
    "export": ExportConfig,
    "simulation": SimulationConfig,
    "identify": IdentifyConfig,
}


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One experiment: a name, a description and its tables (see the module docstring)."""

    name: str = "reproduce"
    description: str = "The study's reproduction: every method, preset and analysis."
    task: TaskConfig = dataclasses.field(default_factory=TaskConfig)
    numerics: NumericsConfig = dataclasses.field(default_factory=NumericsConfig)
    optimize: OptimizeConfig = dataclasses.field(default_factory=OptimizeConfig)
    sensitivity: SensitivityConfig = dataclasses.field(default_factory=SensitivityConfig)
    stepsize: StepsizeConfig = dataclasses.field(default_factory=StepsizeConfig)
    export: ExportConfig = dataclasses.field(default_factory=ExportConfig)
    simulation: SimulationConfig = dataclasses.field(default_factory=SimulationConfig)
    identify: IdentifyConfig = dataclasses.field(default_factory=IdentifyConfig)

    def __post_init__(self) -> None:
        for key in ("name", "description"):
            if not isinstance(getattr(self, key), str):
                raise _fail(key, f"expected a string, got {getattr(self, key)!r}")
        if not self.name or not all(c.isalnum() or c in "-_." for c in self.name):
            raise _fail("name", f"use letters, digits, '-', '_' or '.', got {self.name!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists for tuples; ``budget`` left out when None), as TOML/JSON hold it."""
        out: dict[str, Any] = {"name": self.name, "description": self.description}
        for key in TABLES:
            table = {}
            for f in dataclasses.fields(getattr(self, key)):
                value = getattr(getattr(self, key), f.name)
                if value is None:
                    continue
                table[f.name] = list(value) if isinstance(value, tuple) else value
            out[key] = table
        return out

    def quick(self) -> Experiment:
        """The same pipeline on small budgets: one seed, small populations, few samples."""
        opt = self.optimize
        return dataclasses.replace(
            self,
            name=f"{self.name}-quick",
            optimize=dataclasses.replace(
                opt,
                seeds=opt.seeds[:1],
                budget=None,
                ga={
                    **opt.ga,
                    "population_size": 40,
                    "n_subpopulations": 2,
                    "max_generations": 15,
                    "migration_interval": 5,
                },
                cmaes={**opt.cmaes, "population_size": 32, "max_generations": 20},
                multistart={
                    **opt.multistart,
                    "n_starts": 8,
                    "n_sobol": 64,
                    "n_uniform": 64,
                    "max_iterations": 20,
                },
            ),
            sensitivity=dataclasses.replace(
                self.sensitivity, gradient_samples=64, sobol_samples=64, n_bootstrap=20
            ),
            stepsize=dataclasses.replace(
                self.stepsize,
                presets=self.stepsize.presets[:1],
                steps=(1e-8, 1e-5, 1e-2),
                n_starts=4,
                max_iterations=15,
                options={**self.stepsize.options, "n_sobol": 32, "n_uniform": 0},
            ),
            simulation=dataclasses.replace(
                self.simulation, dt_s=0.002, clearances_m=(0.0, 0.02, 0.05), fit_nominal=False
            ),
            identify=dataclasses.replace(
                self.identify,
                n_starts=2,
                n_iterations=10,
                stationarity_weight=0.0,
                s0_weight=0.0,
                sobol_n=16,
                headline_sobol_n=16,
            ),
        )


def from_dict(data: Mapping[str, Any]) -> Experiment:
    """Build and validate an :class:`Experiment` from nested mappings (a parsed TOML file)."""
    if not isinstance(data, Mapping):
        raise _fail("top level", f"expected a table, got {type(data).__name__}")
    top = {"name", "description", *TABLES}
    unknown = sorted(set(data) - top)
    if unknown:
        raise _fail("top level", f"unknown keys {unknown}; expected some of {sorted(top)}")
    kwargs: dict[str, Any] = {k: data[k] for k in ("name", "description") if k in data}
    for key, cls in TABLES.items():
        table = data.get(key, {})
        if not isinstance(table, Mapping):
            raise _fail(key, f"expected a table [{key}], got {table!r}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(table) - fields)
        if unknown:
            raise _fail(key, f"unknown keys {unknown}; expected some of {sorted(fields)}")
        kwargs[key] = cls(**table)
    return Experiment(**kwargs)


def load(path: str | Path) -> Experiment:
    """Read and validate an experiment TOML file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"config file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"config file {path} is not valid TOML: {err}") from None
    try:
        return from_dict(data)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: {err}") from None


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(experiment: Experiment) -> str:
    """The experiment as TOML text that :func:`load` reads back to an equal experiment."""
    data = experiment.to_dict()
    lines = [f"{k} = {_toml_value(data[k])}" for k in ("name", "description")]
    for key in TABLES:
        lines += ["", f"[{key}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in data[key].items()]
    return "\n".join(lines) + "\n"
