"""Amortized trajectory policy: a small MLP maps a move (start, end angles, t_f) to (B, C).

The policy is trained with optax on the differentiable constrained objective
(:meth:`~baxter_jax.energy.Evaluator.objective`: energy plus the strict penalty) over random
moves, and judged on held-out moves against a per-move optimum (docs/learning.md).

**The box for other durations.** The study's box (Eqs. 11-15) was made for t_f = 12 s. Three
boxes are offered (``policy.box``), C always in the study's range:

- ``"study"``: the study's box as it is. A short move loses its slow shapes (at 6 s,
  B t_f^C is 8-16 times smaller than at 12 s and the lower part of the box does not arrive), a
  long one its slow shapes in time (at 14 s the slowest curve has arrived long before t_f).
- ``"normalized"``: normalized time, (B~, C) in the study's box and B = B~ (12 s / t_f)^C, so
  that B t_f^C = B~ (12 s)^C: the 12-s trajectory played at the speed 12 / t_f (the same shapes
  and the same arrival margin at every t_f). It loses the study box's fast shapes at long t_f.
- ``"hull"`` (the default): B between the smaller and the larger of the two boxes' bounds at
  this t_f, B_lo min(1, r) <= B <= B_hi max(1, r) with r = (12 s / t_f)^C, spaced
  geometrically (the range spans up to a factor 50). It holds both boxes at every t_f and is
  the study's box at 12 s.

Measured (docs/learning.md; per-move optima of 12 moves at each end of [6, 14] s, 2-core CPU):
at 6 s the hull's optima average 25.22 J, the normalized box's 26.14 J, the study's 26.99 J
(one move infeasible in the study's box); at 14 s 28.40 J, 28.90 J, 28.38 J. The hull is the
best or within 0.1 % of it at both ends, so the policy uses it. :func:`compare_boxes` repeats
the measurement in every run (summary.json).

**Strictly inside.** ``policy.output = "clip"`` (the default): unit coordinates
``clip(1/2 + z, m, 1 - m)`` with a straight-through gradient, m = ``INSIDE_MARGIN``: a bound is
reached exactly (47 % of the per-move optima's unit coordinates lie within 0.02 of a bound, docs/
learning.md), never crossed (also in float32), and a small quadratic penalty on the unclipped
excess keeps the logits from running away beyond it. ``"sigmoid"``: ``m + (1 - 2 m)
sigmoid(z)``, whose gradient vanishes towards the bounds.

**Several heads** (``policy.heads = K``, default 16): the network proposes K candidate
trajectories per move and is trained on the relaxed winner-takes-all objective (the best
candidate's, plus a small share of their mean), so near-equal alternative solutions can live
in different heads instead of being averaged; :func:`solver` keeps a move's best candidate
(feasible first, then the lowest objective, at the training's samples) and can refine it by a
few projected-Adam steps on the move's own objective (:func:`projected_adam`).

**Distillation** (off by default, ``train.distill_*``): per-move solutions from the box
centre, computed in batch by :func:`optimize_moves`, regressed on before the objective
training.

**The per-move optimum** (:func:`optimize_moves`): a batched multistart projected Adam in the
same box, all (move, start) lanes at once under one ``jit``: uniform starts in the box, the
energy alone first (the relaxation, as the project's multistart does), then the constrained
objective from there; on held-out moves warm lanes more (the box centre and every head's
output, strict objective only), and their starting points stay candidates; the best
candidate per move at 1201 samples, strictly feasible first, then by its constrained
objective. So the optimum is never a weaker point than the policy's, and a feasible policy's
gap is >= 0.
:func:`reference_optimum` runs the project's multistart (:mod:`baxter_jax.optim.multistart`,
the runner's default budget for ``strict``) on one move, to measure the batched optimizer's gap.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import itertools
import math
import os
import time
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from baxter_jax import params
from baxter_jax.energy import EnergyReport, Evaluator, Move, Task, constrained_objective
from baxter_jax.optim import BoxProblem, load_state, multistart, save_state
from baxter_jax.optim import run as run_optimizer
from baxter_jax.physics.dynamics import BACKENDS
from baxter_jax.problem import SCALE
from baxter_jax.studies.optimization import DEFAULT_OPTIONS
from baxter_jax.util.info import run_info
from baxter_jax.util.io import write_json_atomic, write_text_atomic

__all__ = [
    "BOXES",
    "DISTILL_CHUNK",
    "INSIDE_MARGIN",
    "MOVE_GRADIENTS",
    "OUTPUTS",
    "REFINE_HEADS",
    "T_REFERENCE_S",
    "HeldoutConfig",
    "LearnConfig",
    "MoveDistribution",
    "Policy",
    "PolicyConfig",
    "TrainConfig",
    "box_coefficients",
    "box_units",
    "center_lanes",
    "compare_boxes",
    "distillation_loss",
    "distillation_set",
    "evaluate_heldout",
    "evaluator_for",
    "heldout_moves",
    "load_config",
    "load_heldout",
    "load_policy",
    "normalized_move_loss",
    "optimize_moves",
    "optimizer_of",
    "policy_of",
    "policy_report",
    "projected_adam",
    "reference_optimum",
    "run_learn",
    "solver",
    "train",
    "training_loss",
]

T_REFERENCE_S = params.T_FINAL_S  # the duration the study's box was made for
BOXES = ("normalized", "study", "hull")
OUTPUTS = ("clip", "sigmoid")
MOVE_GRADIENTS = ("normalized", "raw")
REFINE_HEADS = ("all", "best")  # refine every head and keep the best, or the chosen head only
ACTIVATIONS: dict[str, Callable[[Array], Array]] = {
    "silu": jax.nn.silu,
    "tanh": jnp.tanh,
    "relu": jax.nn.relu,
}
DTYPES = ("float32", "float64")
INSIDE_MARGIN = 1e-4  # share of the box width kept free at each bound
CHECKPOINT = "checkpoint"
N = params.N_JOINTS


# ---- configuration ---------------------------------------------------------------------------


def _fail(where: str, message: str) -> ValueError:
    return ValueError(f"config: {where}: {message}")


def _int(where: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise _fail(where, f"expected an integer >= {low}, got {value!r}")
    return int(value)


def _float(where: str, value: Any, low: float, high: float = math.inf, *, open_low=True) -> float:
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    if ok:
        ok = (value > low if open_low else value >= low) and value <= high
    if not ok:
        lo_b = "(" if open_low else "["
        raise _fail(where, f"expected a number in {lo_b}{low}, {high}], got {value!r}")
    return float(value)


def _choice(where: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise _fail(where, f"expected one of {list(allowed)}, got {value!r}")
    return value


class _Section:
    """A table of the TOML config: ``from_dict`` rejects unknown keys, naming them."""

    SECTION: ClassVar[str] = ""

    @classmethod
    def from_dict(cls, values: Any) -> Any:
        if not isinstance(values, Mapping):
            raise _fail(cls.SECTION, f"expected a table, got {values!r}")
        allowed = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
        unknown = sorted(set(values) - set(allowed))
        if unknown:
            where = ", ".join(f"{cls.SECTION}.{k}" for k in unknown)
            raise _fail(where, f"unknown key; allowed: {allowed}")
        return cls(**values)

    def _where(self, name: str) -> str:
        return f"{self.SECTION}.{name}"


@dataclasses.dataclass(frozen=True)
class MoveDistribution(_Section):
    """Random moves: start and end angles independent and uniform in each joint's range shrunk by
    ``range_shrink`` (a share of the width, half of it at each end), t_f uniform in
    [t_final_min_s, t_final_max_s] s."""

    SECTION: ClassVar[str] = "moves"
    range_shrink: float = 0.1
    t_final_min_s: float = 6.0
    t_final_max_s: float = 14.0

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "range_shrink",
            _float(self._where("range_shrink"), self.range_shrink, 0.0, 0.99, open_low=False),
        )
        lo = _float(self._where("t_final_min_s"), self.t_final_min_s, 0.0)
        hi = _float(self._where("t_final_max_s"), self.t_final_max_s, 0.0)
        if hi < lo:
            raise _fail(self._where("t_final_max_s"), f"must be >= t_final_min_s ({lo}), got {hi}")
        object.__setattr__(self, "t_final_min_s", lo)
        object.__setattr__(self, "t_final_max_s", hi)

    def joint_bounds_deg(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (7,) in degrees: the joint ranges shrunk by ``range_shrink``."""
        lo, hi = (np.array(v) for v in zip(*params.JOINT_RANGE_DEG, strict=True))
        margin = 0.5 * self.range_shrink * (hi - lo)
        return lo + margin, hi - margin

    def sample(self, key: Array, n: int, dtype: Any = jnp.float32) -> Move:
        """n random moves (a :class:`Move` of shapes (n, 7), (n, 7), (n,)); jit-traceable."""
        lo, hi = (jnp.asarray(v, dtype) for v in self.joint_bounds_deg())
        k_start, k_end, k_t = jax.random.split(key, 3)
        start = jax.random.uniform(k_start, (n, N), dtype, lo, hi)
        end = jax.random.uniform(k_end, (n, N), dtype, lo, hi)
        t_f = jax.random.uniform(k_t, (n,), dtype, self.t_final_min_s, self.t_final_max_s)
        return Move(start, end, t_f)


@dataclasses.dataclass(frozen=True)
class PolicyConfig(_Section):
    """The MLP: hidden layer widths, activation, and the box of its outputs (see the module)."""

    SECTION: ClassVar[str] = "policy"
    hidden: tuple[int, ...] = (128, 128, 128)
    activation: str = "silu"
    box: str = "hull"
    output: str = "clip"
    heads: int = 16

    def __post_init__(self) -> None:
        if isinstance(self.hidden, str) or not isinstance(self.hidden, (list, tuple)):
            raise _fail(self._where("hidden"), f"expected a list of widths, got {self.hidden!r}")
        widths = tuple(_int(self._where("hidden"), w, 1) for w in self.hidden)
        if not widths:
            raise _fail(self._where("hidden"), "needs at least one hidden layer")
        object.__setattr__(self, "hidden", widths)
        _choice(self._where("activation"), self.activation, tuple(ACTIVATIONS))
        _choice(self._where("box"), self.box, BOXES)
        _choice(self._where("output"), self.output, OUTPUTS)
        _int(self._where("heads"), self.heads, 1)


@dataclasses.dataclass(frozen=True)
class TrainConfig(_Section):
    """Adam with linear warm-up and cosine decay to ``final_lr_fraction * learning_rate``,
    gradients clipped to a global norm of ``clip_norm``; a fresh batch of random moves per step;
    ``n_samples`` time samples per trajectory (also for the per-move optimum's gradients).

    ``move_gradient``: ``"raw"``, the gradient of the batch's mean objective; ``"normalized"``,
    each move's gradient with respect to its 14 unit coordinates scaled to unit length before
    it is passed back through the network (:func:`normalized_move_loss`), so that every move
    of the batch pulls as hard as any other, as each lane of a per-move Adam does. Measured
    worse (docs/learning.md: it weakens the penalty's pull and loses feasibility), kept as an
    option.

    ``excess_weight_J``: with ``policy.output = "clip"``, the loss adds this weight times the
    mean squared distance of the unclipped unit coordinates from the box (keeps them from
    running off beyond a bound, where the straight-through gradient would push them on).

    Distillation (off with ``distill_moves = 0``): before training, ``distill_moves`` random
    moves (their own key) are solved in one batch by projected Adam from the box centre
    (``distill_iterations`` steps of ``distill_solver_lr`` on the constrained objective, see
    :func:`optimize_moves`); the first ``distill_steps`` of the ``steps`` regress the policy's
    unit coordinates on those solutions (mean squared error, batches of ``batch_size`` drawn
    from them), the rest train on the constrained objective, each phase with its own warm-up
    and cosine decay (peak ``learning_rate``, then ``finetune_learning_rate``).
    """

    SECTION: ClassVar[str] = "train"
    steps: int = 8000
    batch_size: int = 256
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    final_lr_fraction: float = 0.01
    clip_norm: float = 1.0
    n_samples: int = 201
    penalty_weight_J: float = params.PENALTY_WEIGHT_J
    checkpoint_every: int = 200
    excess_weight_J: float = 10.0
    move_gradient: str = "raw"
    distill_moves: int = 0
    distill_steps: int = 0
    distill_iterations: int = 300
    distill_solver_lr: float = 0.02
    finetune_learning_rate: float = 1e-3
    wta_epsilon: float = 0.05

    def __post_init__(self) -> None:
        w = self._where
        _int(w("steps"), self.steps, 1)
        _int(w("batch_size"), self.batch_size, 1)
        _float(w("learning_rate"), self.learning_rate, 0.0)
        _int(w("warmup_steps"), self.warmup_steps, 0)
        _float(w("final_lr_fraction"), self.final_lr_fraction, 0.0, 1.0, open_low=False)
        _float(w("clip_norm"), self.clip_norm, 0.0)
        _int(w("n_samples"), self.n_samples, 2)
        _float(w("penalty_weight_J"), self.penalty_weight_J, 0.0)
        _int(w("checkpoint_every"), self.checkpoint_every, 1)
        _float(w("excess_weight_J"), self.excess_weight_J, 0.0, open_low=False)
        _choice(w("move_gradient"), self.move_gradient, MOVE_GRADIENTS)
        _int(w("distill_moves"), self.distill_moves, 0)
        _int(w("distill_steps"), self.distill_steps, 0)
        _int(w("distill_iterations"), self.distill_iterations, 1)
        _float(w("distill_solver_lr"), self.distill_solver_lr, 0.0, 1.0)
        _float(w("finetune_learning_rate"), self.finetune_learning_rate, 0.0)
        _float(w("wta_epsilon"), self.wta_epsilon, 0.0, 1.0, open_low=False)
        if (self.distill_moves == 0) != (self.distill_steps == 0):
            raise _fail(
                w("distill_steps"),
                f"distill_moves ({self.distill_moves}) and distill_steps "
                f"({self.distill_steps}) must both be 0 or both > 0",
            )
        if self.distill_steps >= self.steps:
            raise _fail(w("distill_steps"), f"must be < steps ({self.steps})")
        for phase in self.phases():
            if self.warmup_steps >= phase:
                raise _fail(w("warmup_steps"), f"must be < every phase's steps ({phase})")

    def phases(self) -> tuple[int, ...]:
        """Steps of each phase: (distillation, objective), or (objective,) without it."""
        if self.distill_steps:
            return (self.distill_steps, self.steps - self.distill_steps)
        return (self.steps,)


@dataclasses.dataclass(frozen=True)
class HeldoutConfig(_Section):
    """Held-out moves and their per-move optimum (see :func:`optimize_moves`).

    n_moves: held-out moves (same distribution, their own key); starts: lanes per move;
    relaxed_iterations / strict_iterations: projected-Adam iterations on the energy alone, then
    on the constrained objective; learning_rate: Adam step in units of the box width;
    reference_moves: the first k held-out moves also solved by the project's multistart;
    box_comparison_moves: moves at each of t_f = t_final_min_s and t_final_max_s solved in every
    box of ``BOXES`` (0 skips it); refine_iterations, refine_learning_rate, refine_heads: the
    refined policy that is judged beside the policy alone (:func:`solver`; 0 iterations: none).
    """

    SECTION: ClassVar[str] = "heldout"
    n_moves: int = 128
    starts: int = 32
    relaxed_iterations: int = 200
    strict_iterations: int = 300
    learning_rate: float = 0.02
    reference_moves: int = 2
    box_comparison_moves: int = 16
    refine_iterations: int = 100
    refine_learning_rate: float = 0.01
    refine_heads: str = "all"

    def __post_init__(self) -> None:
        w = self._where
        _int(w("n_moves"), self.n_moves, 1)
        _int(w("starts"), self.starts, 1)
        _int(w("relaxed_iterations"), self.relaxed_iterations, 0)
        _int(w("strict_iterations"), self.strict_iterations, 1)
        _float(w("learning_rate"), self.learning_rate, 0.0, 1.0)
        _int(w("reference_moves"), self.reference_moves, 0)
        if self.reference_moves > self.n_moves:
            raise _fail(w("reference_moves"), f"must be <= n_moves ({self.n_moves})")
        _int(w("box_comparison_moves"), self.box_comparison_moves, 0)
        _int(w("refine_iterations"), self.refine_iterations, 0)
        _float(w("refine_learning_rate"), self.refine_learning_rate, 0.0, 1.0)
        _choice(w("refine_heads"), self.refine_heads, REFINE_HEADS)


@dataclasses.dataclass(frozen=True)
class LearnConfig:
    """The whole run: seed, numerics, moves, policy, training, held-out evaluation."""

    name: str = "learn"
    seed: int = 0
    backend: str = "rnea"
    dtype: str = "float32"
    moves: MoveDistribution = MoveDistribution()
    policy: PolicyConfig = PolicyConfig()
    train: TrainConfig = TrainConfig()
    heldout: HeldoutConfig = HeldoutConfig()

    SECTIONS: ClassVar[dict[str, type]] = {
        "moves": MoveDistribution,
        "policy": PolicyConfig,
        "train": TrainConfig,
        "heldout": HeldoutConfig,
    }

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise _fail("name", f"expected a non-empty string, got {self.name!r}")
        _int("seed", self.seed, 0)
        _choice("backend", self.backend, BACKENDS)
        _choice("dtype", self.dtype, DTYPES)
        if self.policy.heads > 1 and self.train.distill_steps:
            raise _fail("policy.heads", "more than one head does not go with distillation")
        if self.policy.heads > 1 and self.train.move_gradient != "raw":
            raise _fail("policy.heads", 'more than one head needs train.move_gradient = "raw"')

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> LearnConfig:
        """Build from a (TOML) mapping; unknown keys and bad values raise naming the key."""
        allowed = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(allowed))
        if unknown:
            raise _fail(", ".join(unknown), f"unknown key; allowed: {allowed}")
        kwargs = dict(values)
        for name, section in cls.SECTIONS.items():
            if name in kwargs:
                kwargs[name] = section.from_dict(kwargs[name])
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON/TOML): what config.json stores and a resume compares."""
        return dataclasses.asdict(self)


def _merge(base: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def load_config(path: str | os.PathLike[str], quick: bool = False) -> LearnConfig:
    """Read a TOML config; ``quick``: apply its ``[quick]`` table of overrides (same keys)."""
    with open(path, "rb") as fh:
        data = tomllib.load(fh)
    overrides = data.pop("quick", None)
    if quick:
        if overrides is None:
            raise _fail("quick", f"{path} has no [quick] table of overrides")
        data = _merge(data, overrides)
    return LearnConfig.from_dict(data)


# ---- the box and the policy ------------------------------------------------------------------


def _study_box(dtype: Any) -> tuple[Array, Array, Array, Array]:
    return tuple(jnp.asarray(v, dtype) for v in params.box_bounds("paper"))  # type: ignore[return-value]


def box_coefficients(u_B: Array, u_C: Array, t_final_s: Array, box: str) -> tuple[Array, Array]:
    """(B, C) (..., 7) in the study's convention (t in s) of unit box coordinates u in [0, 1].

    ``box="study"``: B and C in the study's box; ``"normalized"``: (B~, C) in it and
    B = B~ (12 s / t_f)^C; ``"hull"``: C in the study's box and B geometrically between the
    smaller and the larger of the two boxes' bounds at this t_f (it holds both).
    t_final_s: (...) in s.
    """
    b_lo, b_hi, c_lo, c_hi = _study_box(u_B.dtype)
    C = c_lo + (c_hi - c_lo) * u_C
    ratio = (T_REFERENCE_S / jnp.asarray(t_final_s, u_B.dtype)[..., None]) ** C
    if box == "hull":
        lo, hi = b_lo * jnp.minimum(ratio, 1.0), b_hi * jnp.maximum(ratio, 1.0)
        return lo * (hi / lo) ** u_B, C
    B = b_lo + (b_hi - b_lo) * u_B
    return (B * ratio if box == "normalized" else B), C


def box_units(B: Array, C: Array, t_final_s: Array, box: str) -> tuple[Array, Array]:
    """The inverse of :func:`box_coefficients`: unit coordinates (u_B, u_C) of (B, C)."""
    b_lo, b_hi, c_lo, c_hi = _study_box(jnp.result_type(B))
    u_C = (C - c_lo) / (c_hi - c_lo)
    ratio = (T_REFERENCE_S / jnp.asarray(t_final_s)[..., None]) ** C
    if box == "hull":
        lo, hi = b_lo * jnp.minimum(ratio, 1.0), b_hi * jnp.maximum(ratio, 1.0)
        return jnp.log(B / lo) / jnp.log(hi / lo), u_C
    if box == "normalized":
        B = B / ratio
    return (B - b_lo) / (b_hi - b_lo), u_C


@dataclasses.dataclass(frozen=True)
class Policy:
    """The MLP policy (immutable model; its parameters are a separate pytree).

    Inputs (22 features): start and end angles scaled to [-1, 1] by the joint ranges, their
    difference, and t_f scaled to [-1, 1] over the distribution's range. Outputs: 14 logits
    per head -> unit coordinates strictly inside (0, 1) -> (B, C) in the policy's box.

    With ``config.heads = K > 1`` (multiple-choice learning) the network proposes K candidate
    trajectories per move (:meth:`candidates`), trained so that the best of them is good
    (:func:`training_loss`); which one a move gets is decided by evaluating them
    (:func:`solver`), so such a policy has no single trajectory of its own to call.
    """

    config: PolicyConfig = PolicyConfig()
    moves: MoveDistribution = MoveDistribution()

    N_FEATURES: ClassVar[int] = 3 * N + 1

    def init(self, key: Array, dtype: Any = jnp.float32) -> dict[str, list[dict[str, Array]]]:
        """Parameters: LeCun-normal hidden layers, zero biases; the output layer zero (every
        move starts at the middle of the box), except that with K > 1 heads its weights start
        small and random (so the heads differ from the first step on)."""
        widths = (self.N_FEATURES, *self.config.hidden)
        keys = jax.random.split(key, len(widths))
        layers = []
        for k, (n_in, n_out) in zip(keys, itertools.pairwise(widths)):
            w = jax.random.normal(k, (n_in, n_out), dtype) / math.sqrt(n_in)
            layers.append({"w": w, "b": jnp.zeros(n_out, dtype)})
        n_out = 2 * N * self.config.heads
        w = jnp.zeros((widths[-1], n_out), dtype)
        if self.config.heads > 1:
            k_out = jax.random.fold_in(key, self.config.heads)
            w = 0.1 * jax.random.normal(k_out, w.shape, dtype) / math.sqrt(widths[-1])
        layers.append({"w": w, "b": jnp.zeros(n_out, dtype)})
        return {"layers": layers}

    def features(self, move: Move) -> Array:
        """(..., 22) normalized inputs of a move."""
        dtype = jnp.result_type(move.start_deg)
        lo, hi = (jnp.asarray(v, dtype) for v in zip(*params.JOINT_RANGE_DEG, strict=True))
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        start = (move.start_deg - mid) / half
        end = (move.end_deg - mid) / half
        t_lo, t_hi = self.moves.t_final_min_s, self.moves.t_final_max_s
        t_half = max(0.5 * (t_hi - t_lo), 1e-3)
        t = (jnp.asarray(move.t_final_s, dtype) - 0.5 * (t_lo + t_hi)) / t_half
        start, end = jnp.broadcast_arrays(start, end)
        t = jnp.broadcast_to(t[..., None], start.shape[:-1] + (1,))
        return jnp.concatenate([start, end, end - start, t], axis=-1)

    def raw_candidates(self, net: Mapping[str, Any], move: Move) -> Array:
        """(..., K, 14) every head's unbounded unit coordinates v (u_B then u_C) before the box.

        ``output="clip"``: v = 1/2 + z, the box is [0, 1] in v; ``"sigmoid"``: v = sigmoid(z)."""
        act = ACTIVATIONS[self.config.activation]
        h = self.features(move)
        *hidden, last = net["layers"]
        for layer in hidden:
            h = act(h @ layer["w"] + layer["b"])
        z = h @ last["w"] + last["b"]
        z = z.reshape(z.shape[:-1] + (self.config.heads, 2 * N))
        return 0.5 + z if self.config.output == "clip" else jax.nn.sigmoid(z)

    def raw_units(self, net: Mapping[str, Any], move: Move) -> Array:
        """(..., 14) a one-head policy's unbounded unit coordinates (:meth:`raw_candidates`)."""
        self._one_head("raw_units")
        return self.raw_candidates(net, move)[..., 0, :]

    def _one_head(self, name: str) -> None:
        if self.config.heads > 1:
            raise ValueError(
                f"Policy.{name}: this policy has {self.config.heads} heads, whose trajectories "
                "are chosen by evaluating them: use learn.solver(policy, evaluator) (or "
                "policy.candidates for all of them)"
            )

    def to_units(self, v: Array) -> Array:
        """Unbounded unit coordinates v -> unit coordinates strictly inside (0, 1).

        ``output="clip"``: v clipped to [m, 1 - m] with a straight-through gradient (the
        gradient at the clipped point passes to v unchanged, as a projected gradient step does),
        so a bound is reached exactly where the optimum lies on it; ``"sigmoid"``:
        m + (1 - 2 m) v, whose gradient vanishes towards the bounds."""
        if self.config.output == "clip":
            # clip(v) + 0 exactly in the forward pass, gradient 1 (straight through)
            clipped = jax.lax.stop_gradient(jnp.clip(v, INSIDE_MARGIN, 1.0 - INSIDE_MARGIN))
            return clipped + (v - jax.lax.stop_gradient(v))
        return INSIDE_MARGIN + (1.0 - 2.0 * INSIDE_MARGIN) * v

    def units(self, net: Mapping[str, Any], move: Move) -> tuple[Array, Array]:
        """Unit box coordinates (u_B, u_C) of a one-head policy, each (..., 7), strictly inside
        (0, 1) (:meth:`to_units`)."""
        u = self.to_units(self.raw_units(net, move))
        return u[..., :N], u[..., N:]

    def candidates(self, net: Mapping[str, Any], move: Move) -> tuple[Array, Array]:
        """(B, C), each (..., K, 7): every head's trajectory, in the study's convention."""
        u = self.to_units(self.raw_candidates(net, move))
        t_f = jnp.asarray(move.t_final_s)[..., None]
        return box_coefficients(u[..., :N], u[..., N:], t_f, self.config.box)

    def __call__(self, net: Mapping[str, Any], move: Move) -> tuple[Array, Array]:
        """(B, C), each (..., 7), in the study's convention (t in s), inside the policy's box
        (a one-head policy; :func:`solver` for any)."""
        self._one_head("__call__")
        u_B, u_C = self.units(net, move)
        return box_coefficients(u_B, u_C, move.t_final_s, self.config.box)


def policy_of(config: LearnConfig) -> Policy:
    """The policy (model) of a config; its parameters come from :func:`train` or :func:`load_policy`."""
    return Policy(config.policy, config.moves)


@functools.cache
def _evaluator(backend: str, dtype: str, n_samples: int) -> Evaluator:
    """One evaluator per numerics setting: the jitted functions below are cached on it."""
    return Evaluator(Task(n_samples=n_samples), backend=backend, dtype=dtype)


def evaluator_for(config: LearnConfig, n_samples: int) -> Evaluator:
    """The (cached) evaluator of a config's backend and dtype with ``n_samples`` samples."""
    return _evaluator(config.backend, config.dtype, n_samples)


def _jdtype(config: LearnConfig) -> Any:
    return jnp.float64 if config.dtype == "float64" else jnp.float32


# ---- training --------------------------------------------------------------------------------


def optimizer_of(train: TrainConfig) -> optax.GradientTransformation:
    """Gradient clipping then Adam on a warm-up + cosine schedule (one per phase)."""

    def schedule(peak: float, steps: int) -> optax.Schedule:
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0,
            peak_value=peak,
            warmup_steps=train.warmup_steps,
            decay_steps=steps,
            end_value=peak * train.final_lr_fraction,
        )

    if train.distill_steps:
        distill, objective = train.phases()
        lr = optax.join_schedules(
            [
                schedule(train.learning_rate, distill),
                schedule(train.finetune_learning_rate, objective),
            ],
            [distill],
        )
    else:
        lr = schedule(train.learning_rate, train.steps)
    return optax.chain(optax.clip_by_global_norm(train.clip_norm), optax.adam(lr))


def training_loss(
    policy: Policy,
    evaluator: Evaluator,
    penalty_weight_J: float,
    excess_weight_J: float = 0.0,
    wta_epsilon: float = 0.0,
) -> Callable[[Any, Move], Array]:
    """loss(net, moves) -> () J: the mean constrained objective of the policy's trajectories,
    plus ``excess_weight_J`` times the mean squared excess of the unclipped unit coordinates
    beyond the box (``policy.output = "clip"``; 0 inside the box).

    With K > 1 heads, a move's objective is the relaxed winner-takes-all
    (1 - ``wta_epsilon``) min_k f_k + ``wta_epsilon`` mean_k f_k over its K candidates: the
    best head learns the move, and the small share of the mean keeps every head near good
    trajectories (a head that never wins would otherwise never learn)."""

    def loss(net: Any, moves: Move) -> Array:
        value, excess, _ = _loss_terms(
            policy, evaluator, penalty_weight_J, excess_weight_J, net, moves, wta_epsilon
        )
        return value + excess

    return loss


def _head_lanes(moves: Move) -> Move:
    """Moves (...) with an axis for the heads, (..., 1), to broadcast over K candidates."""
    return Move(
        moves.start_deg[..., None, :], moves.end_deg[..., None, :], moves.t_final_s[..., None]
    )


def _loss_terms(
    policy, evaluator, penalty_weight_J, excess_weight_J, net, moves, wta_epsilon=0.0
) -> tuple[Array, Array, Array]:
    """(training objective, excess term, mean objective of the trajectories the policy gives)
    of a batch, all J (see :func:`training_loss`; with K heads the last is the mean of each
    move's best head). ``evaluator=None``: the excess term only (the others 0)."""
    zero = jnp.zeros((), jnp.result_type(moves.start_deg))
    value = given = zero
    if evaluator is not None and policy.config.heads == 1:
        B, C = policy(net, moves)
        values = evaluator.objective(B, C, moves, penalty_weight_J=penalty_weight_J, gradient=True)
        value = given = jnp.mean(values)
    elif evaluator is not None:
        B, C = policy.candidates(net, moves)
        values = evaluator.objective(
            B, C, _head_lanes(moves), penalty_weight_J=penalty_weight_J, gradient=True
        )
        best = jnp.min(values, axis=-1)
        value = jnp.mean((1.0 - wta_epsilon) * best + wta_epsilon * jnp.mean(values, -1))
        given = jax.lax.stop_gradient(jnp.mean(best))
    excess = zero
    if policy.config.output == "clip" and excess_weight_J > 0:
        v = policy.raw_candidates(net, moves)
        excess = excess_weight_J * jnp.mean(jnp.sum((v - jnp.clip(v, 0.0, 1.0)) ** 2, axis=-1))
    return value, excess, given


def normalized_move_loss(
    policy: Policy, evaluator: Evaluator, penalty_weight_J: float
) -> Callable[[Any, Move], tuple[Array, Array]]:
    """loss(net, moves) -> (surrogate, mean objective J): the surrogate's gradient with respect
    to the parameters is J^T g^ averaged over the moves, where J is the Jacobian of a move's
    unit coordinates u (14) and g^ = g / |g| its objective's gradient g = d objective / d u
    scaled to unit length (0 where g is 0 or not finite)."""
    box = policy.config.box

    def objective_of_units(u: Array, moves: Move) -> Array:
        B, C = box_coefficients(u[..., :N], u[..., N:], moves.t_final_s, box)
        values = evaluator.objective(B, C, moves, penalty_weight_J=penalty_weight_J, gradient=True)
        return jnp.sum(jnp.where(jnp.isfinite(values), values, 0.0)), values

    def loss(net: Any, moves: Move) -> tuple[Array, Array]:
        u = jnp.concatenate(policy.units(net, moves), axis=-1)
        g, values = jax.grad(objective_of_units, has_aux=True)(jax.lax.stop_gradient(u), moves)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        norm = jnp.linalg.norm(g, axis=-1, keepdims=True)
        g_hat = jnp.where(norm > 0, g / jnp.where(norm > 0, norm, 1.0), 0.0)
        surrogate = jnp.mean(jnp.sum(jax.lax.stop_gradient(g_hat) * u, axis=-1))
        return surrogate, jnp.mean(values)

    return loss


def distillation_loss(policy: Policy) -> Callable[[Any, Move, Array], Array]:
    """loss(net, moves, u) -> (): mean over moves of the squared distance of the policy's
    unclipped unit coordinates (14 per move) from the solutions u (..., 14)."""

    def loss(net: Any, moves: Move, u: Array) -> Array:
        return jnp.mean(jnp.sum((policy.raw_units(net, moves) - u) ** 2, axis=-1))

    return loss


def _keys(seed: int) -> dict[str, Array]:
    root = jax.random.PRNGKey(seed)
    names = ("init", "train", "heldout", "optimum", "boxes", "reference")
    return dict(zip(names, jax.random.split(root, len(names))))


def _initial_state(config: LearnConfig) -> dict[str, Any]:
    policy = policy_of(config)
    net = policy.init(_keys(config.seed)["init"], _jdtype(config))
    steps = config.train.steps
    return {
        "net": net,
        "opt": optimizer_of(config.train).init(net),
        "step": np.zeros((), np.int32),
        "loss_J": np.full(steps, np.nan, np.dtype(config.dtype)),
        "wall_s": np.zeros(steps, np.dtype(config.dtype)),
    }


def _save_checkpoint(folder: Path, state: dict[str, Any]) -> None:
    (folder / CHECKPOINT).mkdir(parents=True, exist_ok=True)
    save_state(folder / CHECKPOINT / "train_state.npz", state)
    write_json_atomic(
        folder / CHECKPOINT / "progress.json",
        {"step": int(state["step"]), "loss_J": float(state["loss_J"][int(state["step"]) - 1])},
    )


DISTILL_CHUNK = 2048  # distillation moves solved per compiled batch (bounds the memory)


def _distill_key(seed: int) -> Array:
    """The distillation moves' key (apart from the others, so that adding them moved none)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), 0x5EED)


def distillation_set(config: LearnConfig, log: Callable[[str], None] | None = None) -> dict:
    """The distillation targets: ``distill_moves`` random moves and their solutions by projected
    Adam from the box centre (:func:`optimize_moves`, gradients with ``train.n_samples``), in
    chunks of ``DISTILL_CHUNK``. Returns start_deg, end_deg (D, 7), t_final_s (D,), u (D, 14)
    (unit coordinates), objective_J (D,) at 1201 samples, wall_s."""
    t = config.train
    dtype = _jdtype(config)
    moves = config.moves.sample(_distill_key(config.seed), t.distill_moves, dtype)
    grad_ev = evaluator_for(config, t.n_samples)
    final_ev = evaluator_for(config, params.N_SAMPLES)
    chunk = min(DISTILL_CHUNK, t.distill_moves)
    n_chunks = -(-t.distill_moves // chunk)
    padded = jax.tree.map(lambda x: jnp.resize(x, (n_chunks * chunk, *x.shape[1:])), moves)
    us, values = [], []
    t0 = time.perf_counter()
    for i in range(n_chunks):
        part = jax.tree.map(lambda x, i=i: x[i * chunk : (i + 1) * chunk], padded)
        best = optimize_moves(
            grad_ev,
            final_ev,
            part,
            jax.random.PRNGKey(0),  # unused: no random lanes
            box=config.policy.box,
            starts=0,
            relaxed_iterations=0,
            strict_iterations=t.distill_iterations,
            learning_rate=t.distill_solver_lr,
            penalty_weight_J=t.penalty_weight_J,
            initial=center_lanes(chunk, dtype),
        )
        us.append(np.asarray(best["u"]))
        values.append(np.asarray(best["objective_J"]))
        if log is not None:
            log(f"distillation targets: {min((i + 1) * chunk, t.distill_moves)}/{t.distill_moves}")
    n = t.distill_moves
    return {
        "start_deg": np.asarray(moves.start_deg),
        "end_deg": np.asarray(moves.end_deg),
        "t_final_s": np.asarray(moves.t_final_s),
        "u": np.concatenate(us)[:n],
        "objective_J": np.concatenate(values)[:n],
        "wall_s": np.float64(time.perf_counter() - t0),
    }


def _step_config(config: LearnConfig) -> LearnConfig:
    """The training steps depend on neither the name nor the held-out settings."""
    return dataclasses.replace(config, name="learn", heldout=HeldoutConfig())


@functools.cache
def _train_step(config: LearnConfig) -> Callable[[Any, Any, Array], tuple[Any, Any, Array]]:
    """The jitted objective step (net, opt, k) -> (net, opt, mean objective of step k's batch)."""
    t = config.train
    policy = policy_of(config)
    evaluator = evaluator_for(config, t.n_samples)
    tx = optimizer_of(t)
    key = _keys(config.seed)["train"]
    batch, dtype = t.batch_size, _jdtype(config)

    normalized = normalized_move_loss(policy, evaluator, t.penalty_weight_J)

    def loss(net: Any, moves: Move) -> tuple[Array, Array]:
        if t.move_gradient == "normalized":
            surrogate, objective = normalized(net, moves)
            excess = _loss_terms(policy, None, 0.0, t.excess_weight_J, net, moves)[1]
            return surrogate + excess, objective
        value, excess, given = _loss_terms(
            policy, evaluator, t.penalty_weight_J, t.excess_weight_J, net, moves, t.wta_epsilon
        )
        return value + excess, given

    @jax.jit
    def step_fn(net: Any, opt: Any, k: Array) -> tuple[Any, Any, Array]:
        moves = config.moves.sample(jax.random.fold_in(key, k), batch, dtype)
        (_, value), grads = jax.value_and_grad(loss, has_aux=True)(net, moves)
        updates, opt = tx.update(grads, opt, net)
        return optax.apply_updates(net, updates), opt, value

    return step_fn


@functools.cache
def _distill_step(config: LearnConfig) -> Callable[..., tuple[Any, Any, Array]]:
    """The jitted regression step (net, opt, k, moves, u) -> (net, opt, mean objective of the
    batch's policy trajectories, for the training curve); batch k drawn from the set."""
    t = config.train
    policy = policy_of(config)
    evaluator = evaluator_for(config, t.n_samples)
    regress = distillation_loss(policy)
    tx = optimizer_of(t)
    key = _keys(config.seed)["train"]

    @jax.jit
    def step_fn(net: Any, opt: Any, k: Array, moves: Move, u: Array) -> tuple[Any, Any, Array]:
        idx = jax.random.randint(jax.random.fold_in(key, k), (t.batch_size,), 0, u.shape[0])
        batch = jax.tree.map(lambda x: x[idx], moves)
        grads = jax.grad(regress)(net, batch, u[idx])
        updates, opt = tx.update(grads, opt, net)
        B, C = policy(net, batch)
        value = jnp.mean(evaluator.objective(B, C, batch, penalty_weight_J=t.penalty_weight_J))
        return optax.apply_updates(net, updates), opt, value

    return step_fn


def train(
    config: LearnConfig,
    folder: str | os.PathLike[str] | None = None,
    *,
    max_steps: int | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train the policy; resumes from ``folder/checkpoint`` when it holds one.

    Step k draws its moves from ``fold_in(key, k)``, so a resumed run is bitwise the
    uninterrupted one (on the CPU); the distillation set is computed once and kept in
    ``folder/checkpoint/distill.npz``. ``max_steps``: stop after that many steps in all (as a
    kill would; train again on the folder to finish). Returns the state: ``net`` (the
    parameters), ``opt``, ``step``, ``loss_J`` (steps,) mean constrained objective per step (J,
    NaN where not run; during distillation that of the regressed batch), ``wall_s`` (steps,)
    cumulative training wall time (s), and ``distill_wall_s`` (s; 0 without distillation).
    """
    folder = None if folder is None else Path(folder)
    state = _initial_state(config)
    ckpt = None if folder is None else folder / CHECKPOINT / "train_state.npz"
    if ckpt is not None and ckpt.exists():
        state = load_state(ckpt, state)
        state["loss_J"], state["wall_s"] = np.array(state["loss_J"]), np.array(state["wall_s"])
    t = config.train
    total = t.steps if max_steps is None else min(max_steps, t.steps)
    start = int(state["step"])
    distill = _distillation(config, folder, log) if t.distill_steps else None
    # one compilation for every config that differs only in name or held-out settings
    step_fn = _train_step(_step_config(config))
    distill_fn = _distill_step(_step_config(config)) if distill is not None else None
    wall0 = float(state["wall_s"][start - 1]) if start else 0.0
    net, opt = state["net"], state["opt"]
    t0 = time.perf_counter()
    for k in range(start, total):
        if k < t.distill_steps:
            net, opt, value = distill_fn(net, opt, jnp.int32(k), distill["moves"], distill["u"])
        else:
            net, opt, value = step_fn(net, opt, jnp.int32(k))
        state["loss_J"][k] = float(value)
        state["wall_s"][k] = wall0 + time.perf_counter() - t0
        done = k + 1
        if folder is not None and (done % t.checkpoint_every == 0 or done == total):
            _save_checkpoint(folder, {**state, "net": net, "opt": opt, "step": np.int32(done)})
        if log is not None and (done % max(1, t.steps // 20) == 0 or done == total):
            phase = "distillation" if k < t.distill_steps else "objective"
            log(f"step {done}/{t.steps} ({phase}): mean objective {float(value):.4f} J")
    state.update(net=net, opt=opt, step=np.int32(max(start, total)))
    state["distill_wall_s"] = float(distill["wall_s"]) if distill is not None else 0.0
    return state


def _distillation(config: LearnConfig, folder: Path | None, log) -> dict[str, Any]:
    """The distillation set as device arrays (moves, u), from the checkpoint when it holds it."""
    path = None if folder is None else folder / CHECKPOINT / "distill.npz"
    if path is not None and path.exists():
        n, dt = config.train.distill_moves, np.dtype(config.dtype)
        like = {
            "start_deg": np.zeros((n, N), dt),
            "end_deg": np.zeros((n, N), dt),
            "t_final_s": np.zeros(n, dt),
            "u": np.zeros((n, 2 * N), dt),
            "objective_J": np.zeros(n, dt),
            "wall_s": np.float64(0.0),
        }
        stored = load_state(path, like)
    else:
        stored = distillation_set(config, log)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            save_state(path, stored)
    dtype = _jdtype(config)
    moves = Move(*(jnp.asarray(stored[k], dtype) for k in ("start_deg", "end_deg", "t_final_s")))
    return {"moves": moves, "u": jnp.asarray(stored["u"], dtype), "wall_s": stored["wall_s"]}


# ---- per-move optima -------------------------------------------------------------------------


def _lane_objectives(
    evaluator: Evaluator, u: Array, moves: Move, box: str, weight: float, relaxed: bool = False
) -> Array:
    B, C = box_coefficients(u[..., :N], u[..., N:], moves.t_final_s, box)
    if relaxed:
        return evaluator.energy(B, C, moves, gradient=True)
    return evaluator.objective(B, C, moves, penalty_weight_J=weight, gradient=True)


def optimize_moves(
    evaluator: Evaluator,
    final_evaluator: Evaluator,
    moves: Move,
    key: Array,
    *,
    box: str = "hull",
    starts: int = 32,
    relaxed_iterations: int = 200,
    strict_iterations: int = 300,
    learning_rate: float = 0.02,
    penalty_weight_J: float = params.PENALTY_WEIGHT_J,
    initial: Array | None = None,
) -> dict[str, Array]:
    """Per-move optima of M moves ((M, 7), (M, 7), (M,)): batched multistart projected Adam.

    ``starts`` lanes per move, uniform in the box (unit coordinates), all M x starts lanes in one
    jitted computation: ``relaxed_iterations`` of projected Adam (step ``learning_rate`` of the
    box width, cosine decay) on the energy alone, then ``strict_iterations`` on the constrained
    objective from there; gradients with ``evaluator``'s samples. ``initial``: (M, k, 14) more
    lanes (unit coordinates, u_B then u_C) that skip the relaxation (warm starts: the box
    centre, a policy's output); their starting points also stay candidates. The best candidate
    of each move is chosen under ``final_evaluator`` (1201 samples): strictly feasible first,
    then by its constrained objective. Returns B, C (M, 7), objective_J (M,), u (M, 14), the
    best candidate's unit coordinates, and lane (M,), its index: the ``starts`` uniform lanes,
    then the k warm lanes after their iterations, then the k warm starting points as they were.
    """
    n_initial = 0 if initial is None else int(initial.shape[1])
    if starts + n_initial < 1:
        raise ValueError(f"optimize_moves needs starts >= 1 or initial lanes, got starts={starts}")
    solve = _solver(
        evaluator,
        final_evaluator,
        box,
        starts,
        n_initial,
        relaxed_iterations,
        strict_iterations,
        learning_rate,
        penalty_weight_J,
    )
    dtype = jnp.result_type(moves.start_deg)
    if initial is None:
        initial = jnp.zeros((moves.t_final_s.shape[0], 0, 2 * N), dtype)
    return solve(key, moves, jnp.asarray(initial, dtype))


def center_lanes(n_moves: int, dtype: Any = jnp.float32) -> Array:
    """(n_moves, 1, 14) warm-start lanes at the box centre (where an untrained policy starts)."""
    return jnp.full((n_moves, 1, 2 * N), 0.5, dtype)


def projected_adam(
    evaluator: Evaluator,
    u: Array,
    moves: Move,
    iterations: int,
    *,
    box: str = "hull",
    learning_rate: float = 0.02,
    penalty_weight_J: float = params.PENALTY_WEIGHT_J,
    relaxed: bool = False,
) -> Array:
    """``iterations`` steps of projected Adam on unit coordinates u (..., 14) of the moves (...):
    step ``learning_rate`` of the box width with cosine decay (to 1 %), each step clipped back
    into [0, 1]; on the constrained objective, or on the energy alone with ``relaxed``, its
    gradient under ``evaluator``'s samples. Every move descends on its own objective (the sum's
    gradient); a non-finite gradient entry is taken as 0. Pure: jit it, vmap it."""
    if iterations == 0:
        return u
    tx = optax.adam(optax.cosine_decay_schedule(learning_rate, iterations, alpha=0.01))

    def total(v: Array) -> Array:
        values = _lane_objectives(evaluator, v, moves, box, penalty_weight_J, relaxed)
        return jnp.sum(jnp.where(jnp.isfinite(values), values, 0.0))

    def body(carry, _):
        v, opt = carry
        g = jax.grad(total)(v)
        updates, opt = tx.update(jnp.where(jnp.isfinite(g), g, 0.0), opt)
        return (jnp.clip(v + updates, 0.0, 1.0), opt), None

    return jax.lax.scan(body, (u, tx.init(u)), None, length=iterations)[0][0]


INFEASIBLE_J = 1e6  # added to an infeasible candidate's objective when candidates are ranked


def _rank(report: EnergyReport, weight: float) -> tuple[Array, Array]:
    """((...) index of the best of K candidates, (..., K) their constrained objectives, inf
    where not finite) of a report of shape (..., K). The best is a strictly feasible candidate
    of the lowest energy where there is one, else the lowest constrained objective (a small
    violation can cost less penalty than it saves energy, so the objective alone may prefer
    an infeasible candidate)."""
    values = constrained_objective(report, weight)
    values = jnp.where(jnp.isfinite(values), values, jnp.inf)
    ranked = jnp.where(report.feasible, values, values + INFEASIBLE_J)
    return jnp.argmin(ranked, axis=-1), values


def _ranked(
    evaluator: Evaluator, u: Array, move: Move, box: str, weight: float
) -> tuple[Array, Array]:
    """:func:`_rank` of the candidates u (..., K, 14) under ``evaluator`` (one report serves
    both the index and the objectives)."""
    B, C = box_coefficients(u[..., :N], u[..., N:], jnp.asarray(move.t_final_s)[..., None], box)
    return _rank(evaluator.report(B, C, _head_lanes(move)), weight)


def _best_head(evaluator: Evaluator, u: Array, move: Move, box: str, weight: float) -> Array:
    """(...) index of the best candidate of u (..., K, 14) under ``evaluator`` (:func:`_ranked`)."""
    return _ranked(evaluator, u, move, box, weight)[0]


def solver(
    policy: Policy,
    evaluator: Evaluator,
    refine_iterations: int = 0,
    *,
    refine_heads: str = "best",
    learning_rate: float = 0.01,
    penalty_weight_J: float = params.PENALTY_WEIGHT_J,
    final_evaluator: Evaluator | None = None,
) -> Callable[[Any, Move], tuple[Array, Array]]:
    """solve(net, move) -> (B, C) (..., 7): the policy's trajectory for any batch of moves.

    One head: the policy's output. K heads: the candidate of the lowest constrained objective
    under ``evaluator`` (K evaluations; at the training's 201 samples they cost about K / 6 of
    one 1201-sample report). ``refine_iterations`` > 0: then that many steps of
    :func:`projected_adam` on the move's constrained objective from there, gradients under
    ``evaluator`` (an amortized warm start with a short per-move refinement: dearer than the
    policy alone, far cheaper than a per-move optimization; docs/learning.md measures the
    trade). Candidates are ranked feasible first, then by the constrained objective.
    ``final_evaluator`` (e.g. 1201 samples): the refined trajectory is kept only where it ranks
    above the one it started from under it (a refinement on 201-sample gradients can end a
    hair beyond a limit that only the finer samples see).

    ``refine_heads="all"`` (K heads): every head is refined, all K at once, and the best of the
    K heads and their K refinements is kept (ranked under ``final_evaluator``, else
    ``evaluator``): K times the gradient steps and 2K candidates ranked (34 times the time of
    the chosen head's refinement with 16 heads on an H200), and a move whose chosen head sits
    in a worse valley than another head's gets that valley's refinement (docs/learning.md
    measures both). Pure: jit it, vmap it."""
    if refine_heads not in REFINE_HEADS:
        raise ValueError(f"refine_heads must be one of {list(REFINE_HEADS)}, got {refine_heads!r}")
    box = policy.config.box

    def refine(u0: Array, move: Move) -> Array:
        return projected_adam(
            evaluator,
            u0,
            move,
            refine_iterations,
            box=box,
            learning_rate=learning_rate,
            penalty_weight_J=penalty_weight_J,
        )

    def solve(net: Any, move: Move) -> tuple[Array, Array]:
        u = policy.to_units(policy.raw_candidates(net, move))  # (..., K, 14)
        if refine_iterations and refine_heads == "all" and policy.config.heads > 1:
            u0 = jax.lax.stop_gradient(u)
            both = jnp.concatenate([u0, refine(u0, _head_lanes(move))], axis=-2)  # (..., 2K, 14)
            ranking = final_evaluator or evaluator
            pick = _best_head(ranking, both, move, box, penalty_weight_J)
            u = jnp.take_along_axis(both, pick[..., None, None], axis=-2)[..., 0, :]
            return box_coefficients(u[..., :N], u[..., N:], move.t_final_s, box)
        if policy.config.heads > 1:
            best = _best_head(evaluator, u, move, box, penalty_weight_J)
            u = jnp.take_along_axis(u, best[..., None, None], axis=-2)
        u = u[..., 0, :]
        if refine_iterations:
            u0 = jax.lax.stop_gradient(u)
            u = refine(u0, move)
            if final_evaluator is not None:
                both = jnp.stack([u0, u], axis=-2)
                pick = _best_head(final_evaluator, both, move, box, penalty_weight_J)
                u = jnp.take_along_axis(both, pick[..., None, None], axis=-2)[..., 0, :]
        return box_coefficients(u[..., :N], u[..., N:], move.t_final_s, box)

    return solve


def policy_report(
    policy: Policy,
    choice_evaluator: Evaluator,
    final_evaluator: Evaluator,
    *,
    penalty_weight_J: float = params.PENALTY_WEIGHT_J,
    fallback_fraction: float = 1 / 64,
) -> Callable[[Any, Move], tuple[Array, Array, EnergyReport]]:
    """solve(net, moves) -> (B, C, report): the policy's trajectories of n moves (shape (n,))
    and their report under ``final_evaluator`` (e.g. 1201 samples), with the heads chosen cheaply.

    With K heads, each move's head is chosen (feasible first, then by the constrained objective)
    under ``choice_evaluator``, a coarser grid (e.g. 51 samples: K reports of 51 samples cost
    about K / 24 of one of 1201), and only that head gets the fine report. A head that is
    feasible on the coarse grid can exceed a limit between its samples: where the fine report is
    not strictly feasible, the move's K heads are ranked again under ``final_evaluator`` (the
    choice :func:`solver` makes with it), for the first ``ceil(fallback_fraction * n)`` such
    moves; moves beyond that keep the coarse choice, and their report says whether it is
    feasible. ``fallback_fraction=0``: no second look. One head: the policy's output and its
    report. Pure: jit it (the fallback's capacity is static)."""
    if not 0.0 <= fallback_fraction <= 1.0:
        raise ValueError(f"fallback_fraction must be in [0, 1], got {fallback_fraction!r}")
    choose = solver(policy, choice_evaluator, penalty_weight_J=penalty_weight_J)

    def solve(net: Any, moves: Move) -> tuple[Array, Array, EnergyReport]:
        if jnp.ndim(moves.t_final_s) != 1:
            raise ValueError(
                f"policy_report takes moves of shape (n,), got t_final_s of shape "
                f"{jnp.shape(moves.t_final_s)} (vmap or reshape for other batch shapes)"
            )
        B, C = choose(net, moves)
        report = final_evaluator.report(B, C, moves)
        n = B.shape[0]
        capacity = min(n, math.ceil(fallback_fraction * n))
        if policy.config.heads == 1 or capacity == 0:
            return B, C, report
        (rows,) = jnp.nonzero(~report.feasible, size=capacity, fill_value=n)
        taken = jnp.minimum(rows, n - 1)  # rows == n: no move (dropped when written back)
        lanes = jax.tree.map(lambda x: x[taken], moves)
        B_k, C_k = policy.candidates(net, lanes)  # (capacity, K, 7)
        again = final_evaluator.report(B_k, C_k, _head_lanes(lanes))
        pick = _rank(again, penalty_weight_J)[0]
        at = jnp.arange(capacity)

        def write(full: Array, part: Array) -> Array:
            return full.at[rows].set(part[at, pick], mode="drop")

        report = EnergyReport(*(write(f, p) for f, p in zip(report, again)))
        return write(B, B_k), write(C, C_k), report

    return solve


@functools.cache
def _solver(
    evaluator: Evaluator,
    final_evaluator: Evaluator,
    box: str,
    starts: int,
    n_initial: int,
    relaxed_iterations: int,
    strict_iterations: int,
    learning_rate: float,
    penalty_weight_J: float,
) -> Callable[[Array, Move, Array], dict[str, Array]]:
    """The jitted batched multistart of :func:`optimize_moves` (compiled once per batch shape)."""

    def stage(u: Array, lanes: Move, n: int, relaxed: bool) -> Array:
        return projected_adam(
            evaluator,
            u,
            lanes,
            n,
            box=box,
            learning_rate=learning_rate,
            penalty_weight_J=penalty_weight_J,
            relaxed=relaxed,
        )

    @jax.jit
    def solve(key: Array, moves: Move, initial: Array) -> dict[str, Array]:
        dtype = jnp.result_type(moves.start_deg)
        n_moves = moves.t_final_s.shape[0]
        lanes = Move(
            moves.start_deg[:, None, :], moves.end_deg[:, None, :], moves.t_final_s[:, None]
        )
        u = jax.random.uniform(key, (n_moves, starts, 2 * N), dtype)
        u = jnp.concatenate([u, jnp.clip(initial, 0.0, 1.0)], axis=1)
        relaxed = stage(u, lanes, relaxed_iterations, relaxed=True)
        u = jnp.concatenate([relaxed[:, :starts], u[:, starts:]], axis=1)  # warm lanes skip it
        u = stage(u, lanes, strict_iterations, relaxed=False)
        # the warm lanes' starting points stay candidates: never a weaker point than a warm start
        u = jnp.concatenate([u, jnp.clip(initial, 0.0, 1.0)], axis=1)
        best, values = _ranked(final_evaluator, u, moves, box, penalty_weight_J)
        u_best = jnp.take_along_axis(u, best[:, None, None], axis=1)[:, 0]
        B, C = box_coefficients(u_best[:, :N], u_best[:, N:], moves.t_final_s, box)
        return {
            "B": B,
            "C": C,
            "objective_J": jnp.take_along_axis(values, best[:, None], axis=1)[:, 0],
            "u": u_best,
            "lane": best,
        }

    return solve


def reference_optimum(
    evaluator: Evaluator,
    start_deg: np.ndarray,
    end_deg: np.ndarray,
    t_final_s: float,
    *,
    box: str = "hull",
    seed: int = 0,
    penalty_weight_J: float = params.PENALTY_WEIGHT_J,
) -> tuple[np.ndarray, np.ndarray]:
    """The project's multistart (the runner's default ``strict`` budget) on one move, over
    (B~, C) in the study's box (B = B~ under ``box="study"``). Returns B, C (7,) each."""
    dtype = _jdtype_of(evaluator)
    move = Move(
        jnp.asarray(start_deg, dtype), jnp.asarray(end_deg, dtype), jnp.asarray(t_final_s, dtype)
    )
    b_lo, b_hi, c_lo, c_hi = params.box_bounds("paper")
    lower, upper = np.concatenate([b_lo, c_lo]), np.concatenate([b_hi, c_hi])

    def coefficients(x: Array) -> tuple[Array, Array]:
        u_B = (x[..., :N] - b_lo) / (b_hi - b_lo)
        u_C = (x[..., N:] - c_lo) / (c_hi - c_lo)
        return box_coefficients(u_B.astype(dtype), u_C.astype(dtype), move.t_final_s, box)

    def objective(x: Array) -> Array:
        return evaluator.objective(*coefficients(x), move, penalty_weight_J=penalty_weight_J)

    def energy(x: Array) -> Array:
        return evaluator.energy(*coefficients(x), move)

    relaxation = BoxProblem(lower, upper, energy, scale=SCALE, dtype=evaluator.dtype)
    problem = BoxProblem(
        lower, upper, objective, scale=SCALE, relaxation=relaxation, dtype=evaluator.dtype
    )
    config = multistart.Config.from_dict(DEFAULT_OPTIONS["multistart"])
    steps = -(-config.max_iterations // config.iterations_per_step)
    out = run_optimizer(multistart, jax.random.PRNGKey(seed), problem, config, max_steps=steps)
    B, C = coefficients(jnp.asarray(out.result.x, dtype))
    return np.asarray(B), np.asarray(C)


def _jdtype_of(evaluator: Evaluator) -> Any:
    return jnp.float64 if evaluator.dtype == "float64" else jnp.float32


def _timed(fn: Callable[[], Any], repeats: int = 1) -> tuple[Any, float]:
    """(result, wall s per call) of ``fn`` run ``repeats`` times after one untimed warm-up."""
    out = jax.block_until_ready(fn())
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn())
    return out, (time.perf_counter() - t0) / repeats


def _optimum_kwargs(config: LearnConfig) -> dict[str, Any]:
    h = config.heldout
    return {
        "starts": h.starts,
        "relaxed_iterations": h.relaxed_iterations,
        "strict_iterations": h.strict_iterations,
        "learning_rate": h.learning_rate,
        "penalty_weight_J": config.train.penalty_weight_J,
    }


def compare_boxes(config: LearnConfig) -> list[dict[str, Any]]:
    """Per-move optima in every box of ``BOXES`` on ``box_comparison_moves`` moves at each end
    of the t_f range: feasible counts and the mean optimum energy over the moves feasible in
    all boxes (J)."""
    n = config.heldout.box_comparison_moves
    dtype = _jdtype(config)
    grad_ev = evaluator_for(config, config.train.n_samples)
    final_ev = evaluator_for(config, params.N_SAMPLES)
    rows = []
    key = _keys(config.seed)["boxes"]
    for t_f in sorted({config.moves.t_final_min_s, config.moves.t_final_max_s}):
        moves = config.moves.sample(jax.random.fold_in(key, int(t_f * 1000)), n, dtype)
        moves = Move(moves.start_deg, moves.end_deg, jnp.full((n,), t_f, dtype))
        reports = {}
        for box in BOXES:
            best = optimize_moves(grad_ev, final_ev, moves, key, box=box, **_optimum_kwargs(config))
            reports[box] = final_ev.report(best["B"], best["C"], moves)
        every = np.logical_and.reduce([np.asarray(r.feasible) for r in reports.values()])
        row: dict[str, Any] = {
            "t_final_s": t_f,
            "moves": n,
            "feasible_in_every_box": int(every.sum()),
        }
        for box, rep in reports.items():
            energy = np.asarray(rep.energy_J)
            row[f"{box}_feasible"] = int(np.asarray(rep.feasible).sum())
            row[f"{box}_mean_energy_J"] = float(energy[every].mean()) if every.any() else None
        rows.append(row)
    return rows


# ---- the study -------------------------------------------------------------------------------


def load_policy(folder: str | os.PathLike[str]) -> tuple[Policy, Any, LearnConfig]:
    """(policy, parameters, config) of a results folder written by :func:`run_learn`."""
    import json

    folder = Path(folder)
    with open(folder / "config.json") as fh:
        config = LearnConfig.from_dict(json.load(fh)["config"])
    policy = policy_of(config)
    net = load_state(folder / "params.npz", policy.init(jax.random.PRNGKey(0), _jdtype(config)))
    return policy, net, config


def load_heldout(folder: str | os.PathLike[str], dtype: Any) -> tuple[list[dict[str, Any]], Move]:
    """(rows, moves) of a results folder's ``heldout.json``: its rows as written, and their
    moves (n,) in ``dtype``, in the rows' order."""
    import json

    rows = json.loads((Path(folder) / "heldout.json").read_text())
    moves = Move(
        *(jnp.asarray([r[k] for r in rows], dtype) for k in ("start_deg", "end_deg", "t_final_s"))
    )
    return rows, moves


def heldout_moves(config: LearnConfig) -> Move:
    """The held-out moves: the training distribution with a key of their own."""
    return config.moves.sample(
        _keys(config.seed)["heldout"], config.heldout.n_moves, _jdtype(config)
    )


def evaluate_heldout(
    config: LearnConfig, net: Any, log: Callable[[str], None] | None = None
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Rows of heldout.json and the summary's statistics and timings (s)."""
    policy = policy_of(config)
    moves = heldout_moves(config)
    m = config.heldout.n_moves
    final_ev = evaluator_for(config, params.N_SAMPLES)
    grad_ev = evaluator_for(config, config.train.n_samples)

    h, weight = config.heldout, config.train.penalty_weight_J

    def timed_solver(refine_iterations: int) -> tuple[Array, Array, Any, float, float]:
        """(B, C, 1201-sample report, s per batch for (B, C), s with the report); a refined
        solver is timed with its report only (one compilation less: the report is a small
        part of a refinement's cost), its time alone NaN (and not reported)."""
        solve = jax.jit(
            solver(
                policy,
                grad_ev,
                refine_iterations,
                refine_heads=h.refine_heads,
                learning_rate=h.refine_learning_rate,
                penalty_weight_J=weight,
                final_evaluator=final_ev,
            )
        )

        @jax.jit
        def with_report(net: Any, moves: Move) -> tuple[Array, Array, Any]:
            B, C = solve(net, moves)
            return B, C, final_ev.report(B, C, moves)

        (B, C, report), report_s = _timed(lambda: with_report(net, moves), repeats=3)
        solve_s = math.nan
        if not refine_iterations:
            _, solve_s = _timed(lambda: solve(net, moves), repeats=10)
        return B, C, report, solve_s, report_s

    B, C, report, infer_s, infer_report_s = timed_solver(0)
    if log:
        log(f"held-out: policy on {m} moves in {infer_report_s:.3g} s; per-move optima ...")
    refined = timed_solver(h.refine_iterations) if h.refine_iterations else None

    # warm lanes: the box centre and every head's output (so the optimum is at least a local
    # refinement of the policy's trajectories, never a weaker point than them)
    u_heads = policy.to_units(policy.raw_candidates(net, moves))  # (m, K, 14)
    initial = jnp.concatenate([center_lanes(m, u_heads.dtype), u_heads], axis=1)
    k = config.policy.heads
    t0 = time.perf_counter()
    best = optimize_moves(
        grad_ev,
        final_ev,
        moves,
        _keys(config.seed)["optimum"],
        box=config.policy.box,
        initial=initial,
        **_optimum_kwargs(config),
    )
    best = jax.block_until_ready(best)
    optimum_s = time.perf_counter() - t0
    optimum = final_ev.report(best["B"], best["C"], moves)
    refined_won = np.zeros(m, bool)
    if refined is not None:
        # the refined policy is a candidate too (the optimum is the best point known): ranked
        # against the batched optimum at 1201 samples as the optimum's own lanes are
        B_r, C_r, report_r = refined[:3]
        both = EnergyReport(*(jnp.stack([o, r], axis=1) for o, r in zip(optimum, report_r)))
        won = _rank(both, weight)[0] == 1

        def pick(o: Array, r: Array) -> Array:
            return jnp.where(won.reshape((m,) + (1,) * (o.ndim - 1)), r, o)

        best = {**best, "B": pick(best["B"], B_r), "C": pick(best["C"], C_r)}
        optimum = EnergyReport(*(pick(o, r) for o, r in zip(optimum, report_r)))
        refined_won = np.asarray(won)

    e_pol, e_opt = np.asarray(report.energy_J, float), np.asarray(optimum.energy_J, float)
    f_pol, f_opt = np.asarray(report.feasible), np.asarray(optimum.feasible)
    gap = 100.0 * (e_pol - e_opt) / e_opt
    start, end, t_f = (
        np.asarray(a, float) for a in (moves.start_deg, moves.end_deg, moves.t_final_s)
    )
    rows = [
        {
            "start_deg": start[i].tolist(),
            "end_deg": end[i].tolist(),
            "t_final_s": float(t_f[i]),
            "B": np.asarray(B[i], float).tolist(),
            "C": np.asarray(C[i], float).tolist(),
            "energy_J": float(e_pol[i]),
            "optimum_energy_J": float(e_opt[i]),
            "optimum_B": np.asarray(best["B"][i], float).tolist(),
            "optimum_C": np.asarray(best["C"][i], float).tolist(),
            "gap_percent": float(gap[i]),
            "feasible": bool(f_pol[i]),
            "optimum_feasible": bool(f_opt[i]),
        }
        for i in range(m)
    ]
    # warm lanes: centre, K heads; then as they were (moves the refined policy won: not counted)
    lane = (np.asarray(best["lane"]) - h.starts)[~refined_won]
    stats: dict[str, Any] = {
        "moves": m,
        "optimum_lane_won": {
            "uniform_start": int((lane < 0).sum()),
            "box_centre": int(((lane == 0) | (lane == k + 1)).sum()),
            "policy_output_refined": int(((lane >= 1) & (lane <= k)).sum()),
            "policy_output_as_is": int((lane > k + 1).sum()),
            "refined_policy": int(refined_won.sum()),
        },
        "optimum_feasible": int(f_opt.sum()),
        "policy_feasible": int(f_pol.sum()),
        "policy_feasible_where_optimum_feasible": int((f_pol & f_opt).sum()),
        **_gap_stats(gap, f_pol, f_opt),
        "mean_gap_percent_where_optimum_feasible": _mean(gap[f_opt]),
        "mean_policy_energy_J": _mean(e_pol[f_opt & f_pol]),
        "mean_optimum_energy_J": _mean(e_opt[f_opt & f_pol]),
        "timings_s": {
            "policy_inference_per_move": infer_s / m,
            "policy_inference_and_report_per_move": infer_report_s / m,
            "optimum_per_move_batched_incl_compile": optimum_s / m,
            "optimum_batch_wall": optimum_s,
        },
    }

    def judged(name: str, B_x, C_x, rep) -> np.ndarray:
        """Per-move columns and summary statistics of another trajectory per move."""
        e_x, f_x = np.asarray(rep.energy_J, float), np.asarray(rep.feasible)
        gap_x = 100.0 * (e_x - e_opt) / e_opt
        for i, row in enumerate(rows):
            row[f"{name}_B"] = np.asarray(B_x[i], float).tolist()
            row[f"{name}_C"] = np.asarray(C_x[i], float).tolist()
            row[f"{name}_energy_J"] = float(e_x[i])
            row[f"{name}_gap_percent"] = float(gap_x[i])
            row[f"{name}_feasible"] = bool(f_x[i])
        stats[name] = {
            "feasible": int(f_x.sum()),
            "feasible_where_optimum_feasible": int((f_x & f_opt).sum()),
            **_gap_stats(gap_x, f_x, f_opt),
        }
        return gap_x

    if refined is not None:
        B_r, C_r, report_r, _, refine_report_s = refined
        judged("refined", B_r, C_r, report_r)
        stats["refined"].update(
            iterations=h.refine_iterations,
            heads=h.refine_heads if k > 1 else "best",
            learning_rate=h.refine_learning_rate,
            gradient_samples=config.train.n_samples,
        )
        stats["timings_s"]["refined_policy_and_report_per_move"] = refine_report_s / m
    if k > 1:  # which head each move got (the solver's choice at the training's samples)
        head = np.asarray(_best_head(grad_ev, u_heads, moves, config.policy.box, weight))
        for i, row in enumerate(rows):
            row["head"] = int(head[i])
        stats["moves_per_head"] = np.bincount(head, minlength=k).tolist()
    stats["reference"] = _reference_check(config, moves, best, final_ev, grad_ev, log)
    return rows, stats


def _gap_stats(gap: np.ndarray, feasible: np.ndarray, optimum_feasible: np.ndarray) -> dict:
    """Mean, median, 90th percentile and max gap (%) over the moves where both are feasible."""
    g = gap[feasible & optimum_feasible]
    return {
        "mean_gap_percent": _mean(g),
        "median_gap_percent": _median(g),
        "p90_gap_percent": float(np.percentile(g, 90)) if g.size else None,
        "max_gap_percent": _max(g),
    }


def _reference_check(config, moves, best, final_ev, grad_ev, log) -> dict[str, Any]:
    """The batched optimum against the project's multistart on the first reference_moves."""
    k = config.heldout.reference_moves
    if k == 0:
        return {"moves": 0}
    rows, walls = [], []
    for i in range(k):
        if log:
            log(f"reference multistart on held-out move {i + 1}/{k} ...")
        t0 = time.perf_counter()
        B, C = reference_optimum(
            final_ev,
            np.asarray(moves.start_deg[i]),
            np.asarray(moves.end_deg[i]),
            float(moves.t_final_s[i]),
            box=config.policy.box,
            seed=config.seed,
            penalty_weight_J=config.train.penalty_weight_J,
        )
        walls.append(time.perf_counter() - t0)
        one = Move(moves.start_deg[i], moves.end_deg[i], moves.t_final_s[i])
        ref = final_ev.report(jnp.asarray(B), jnp.asarray(C), one)
        mine = final_ev.report(best["B"][i], best["C"][i], one)
        e_ref, e_mine = float(ref.energy_J), float(mine.energy_J)
        rows.append(
            {
                "move": i,
                "reference_energy_J": e_ref,
                "reference_feasible": bool(ref.feasible),
                "batched_energy_J": e_mine,
                "batched_feasible": bool(mine.feasible),
                "batched_gap_percent": 100.0 * (e_mine - e_ref) / e_ref,
                "reference_wall_s": walls[-1],
            }
        )
    gaps = np.array(
        [
            r["batched_gap_percent"]
            for r in rows
            if r["reference_feasible"] and r["batched_feasible"]
        ]
    )
    return {
        "moves": k,
        "method": "baxter_jax.optim.multistart, studies.optimization.DEFAULT_OPTIONS, strict",
        "mean_batched_gap_percent": _mean(gaps),
        "max_batched_gap_percent": _max(gaps),
        "reference_wall_s_per_move_incl_compile": float(np.mean(walls)),
        "rows": rows,
    }


def _mean(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if x.size else None


def _median(x: np.ndarray) -> float | None:
    return float(np.median(x)) if x.size else None


def _max(x: np.ndarray) -> float | None:
    return float(np.max(x)) if x.size else None


def _write_training_csv(path: Path, state: dict[str, Any]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(("step", "mean_objective_J", "wall_s"))
    for k in range(int(state["step"])):
        writer.writerow((k + 1, repr(float(state["loss_J"][k])), repr(float(state["wall_s"][k]))))
    write_text_atomic(path, buffer.getvalue())


def _figures(folder: Path, state: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = int(state["step"])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(np.arange(1, n + 1), state["loss_J"][:n], lw=0.8)
    ax.set_xlabel("training step")
    ax.set_ylabel("mean constrained objective of a batch (J)")
    ax.set_yscale("log")
    ax.set_title("policy training")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(folder / "training_curve.png", dpi=120)
    plt.close(fig)

    def gaps(prefix: str) -> list[float]:
        return [
            r[prefix + "gap_percent"]
            for r in rows
            if r[prefix + "feasible"] and r["optimum_feasible"]
        ]

    series = [("policy", gaps(""))]
    if rows and "refined_gap_percent" in rows[0]:
        series.append(("policy refined", gaps("refined_")))
    values = [x for _, g in series for x in g]
    bins = np.histogram_bin_edges(values or [0.0], bins=max(5, min(40, len(values) // 3 or 1)))
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, g in series:
        ax.hist(g, bins=bins, alpha=0.6, label=f"{label} ({len(g)} moves)")
    ax.set_xlabel("energy gap to the per-move optimum (%)")
    ax.set_ylabel("held-out moves (count)")
    ax.set_title(f"{len(rows)} held-out moves, where both trajectories are feasible")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(folder / "gap_histogram.png", dpi=120)
    plt.close(fig)


def run_learn(
    config: LearnConfig,
    folder: str | os.PathLike[str],
    *,
    resume: bool = False,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train (resumably), evaluate the held-out moves, write the results folder; the summary.

    ``folder`` must be new and empty (the CLI claims it with ``util.io.claim_results_dir``) unless ``resume``, in
    which case its config.json must hold the same config. Writes config.json, params.npz,
    training.csv, heldout.json, training_curve.png, gap_histogram.png, summary.json.
    """
    import json

    folder = Path(folder)
    if resume:
        with open(folder / "config.json") as fh:
            stored = json.load(fh)["config"]
        if json.loads(json.dumps(config.to_dict())) != stored:
            raise ValueError(f"--resume {folder}: the config differs from the stored run's")
    else:
        write_json_atomic(folder / "config.json", {"config": config.to_dict(), **run_info()})
    state = train(config, folder, log=log)
    save_state(folder / "params.npz", state["net"])
    _write_training_csv(folder / "training.csv", state)
    rows, stats = evaluate_heldout(config, state["net"], log)
    write_json_atomic(folder / "heldout.json", rows)
    box_rows = compare_boxes(config) if config.heldout.box_comparison_moves else []
    _figures(folder, state, rows)
    summary = {
        "config": config.to_dict(),
        "move_distribution": (
            f"start, end ~ U(joint ranges shrunk by {config.moves.range_shrink:g}), "
            f"t_f ~ U[{config.moves.t_final_min_s:g}, {config.moves.t_final_max_s:g}] s"
        ),
        "box": config.policy.box,
        "optimum_method": (
            "batched multistart projected Adam (studies.learn.optimize_moves): "
            f"{config.heldout.starts} uniform starts per move ({config.heldout.relaxed_iterations} "
            f"relaxed + {config.heldout.strict_iterations} strict iterations) and two warm lanes "
            f"(the box centre and the policy's output, {config.heldout.strict_iterations} strict "
            "iterations), the best by its constrained objective at 1201 samples"
        ),
        "training": {
            "steps": int(state["step"]),
            "final_mean_objective_J": float(state["loss_J"][int(state["step"]) - 1]),
            "first_mean_objective_J": float(state["loss_J"][0]),
            "wall_s": float(state["wall_s"][int(state["step"]) - 1]),
            "moves_seen": int(state["step"]) * config.train.batch_size,
            "distill_moves": config.train.distill_moves,
            "distill_steps": config.train.distill_steps,
            "distill_targets_wall_s": state["distill_wall_s"],
        },
        "heldout": stats,
        "box_comparison": box_rows,
        "run_info": run_info(),
    }
    write_json_atomic(folder / "summary.json", summary)
    return summary
