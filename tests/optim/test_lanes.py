"""Seeds as lanes of one program (``run_lanes``): each lane is its seed's run, with its own stop,
history and checkpoint, and an interrupted lane resumes alone with ``run``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from optim_problems import CENTER_IN, LOWER, SCALE, UPPER, cut_sphere_relaxed, sphere_in

from baxter_jax.optim import BoxProblem, cmaes, ga, multistart, run, run_lanes

KEYS = [jax.random.PRNGKey(s) for s in (0, 1, 2)]


@functools.cache
def max_distance() -> BoxProblem:
    """max_i |x_i - c_i| * scale_i / 100: no rounding in its reduction (a max), so its values
    are bitwise the same however XLA batches them; minimum 0 at c (inside the box)."""
    c, s = jnp.asarray(CENTER_IN), jnp.asarray(SCALE / 100.0)

    def fun(x: jax.Array) -> jax.Array:
        return jnp.max(jnp.abs(x - c) * s, axis=-1)

    return BoxProblem(LOWER, UPPER, fun, scale=SCALE)


def _bytes(tree) -> list[bytes]:
    return [np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(tree)]


def test_ga_lanes_are_bitwise_the_seeds_run_alone_where_the_objective_does_not_round() -> None:
    # The GA's own arithmetic is elementwise: with an objective whose reduction is exact, each
    # lane is bitwise its seed's run alone (state, history, result), the blocks cut unevenly.
    problem, cfg = max_distance(), ga.Config(population_size=40, max_generations=30)
    lanes = run_lanes(ga, KEYS, problem, cfg, max_steps=23, block_steps=5)
    for key, lane in zip(KEYS, lanes, strict=True):
        alone = run(ga, key, problem, cfg, max_steps=23, block_steps=5)
        assert _bytes(lane.state) == _bytes(alone.state)
        for k in ("step", "best_f", "mean_f", "n_fev", "n_gev"):
            np.testing.assert_array_equal(lane.history[k], alone.history[k])
        assert lane.stop == alone.stop == "max_steps"
        assert lane.result.fun == alone.result.fun


@pytest.mark.parametrize(
    "mod, problem, cfg",
    [
        (ga, sphere_in, ga.Config(population_size=60, max_generations=60)),
        (cmaes, sphere_in, cmaes.Config(max_generations=200)),
        (cmaes, cut_sphere_relaxed, cmaes.Config(max_generations=120, relaxed_fraction=0.4)),
        (multistart, sphere_in, multistart.Config(n_starts=4, n_sobol=32, n_uniform=0)),
    ],
    ids=["ga", "cmaes", "cmaes-relaxed", "multistart"],
)
def test_every_lane_solves_its_run_with_its_own_stop_and_count(mod, problem, cfg) -> None:
    problem = problem()
    lanes = run_lanes(mod, KEYS, problem, cfg, max_steps=400, block_steps=7)
    alone = [run(mod, key, problem, cfg, max_steps=400, block_steps=7) for key in KEYS]
    for lane, one in zip(lanes, alone, strict=True):
        # the same quality as alone: the analytic optimum (inside the box) of its problem
        assert lane.result.fun <= max(10 * one.result.fun, 1e-6)
        h = lane.history
        assert h["step"].tolist() == list(range(1, len(h["step"]) + 1))
        assert (lane.result.n_fev, lane.result.n_gev) == (int(h["n_fev"][-1]), int(h["n_gev"][-1]))
        assert lane.stop in ("optimizer", "max_steps")
    if mod is not ga:  # the stopping tests fire per lane, at different steps
        assert len({len(lane.history["step"]) for lane in lanes}) > 1 or all(
            lane.stop == "optimizer" for lane in lanes
        )
    if problem is sphere_in() and mod is not ga:  # the local searches end at the centre
        tol = 1e-3 * (UPPER - LOWER)
        for lane in lanes:
            assert np.all(np.abs(np.asarray(lane.result.x) - CENTER_IN) <= tol)


def test_max_evaluations_stops_each_lane_like_a_run_alone() -> None:
    problem, cfg = max_distance(), ga.Config(population_size=40, max_generations=50)
    lanes = run_lanes(ga, KEYS, problem, cfg, max_steps=50, block_steps=8, max_evaluations=410)
    for lane in lanes:
        assert lane.stop == "max_evaluations"
        assert lane.result.n_fev == 440  # the initial 40 and 10 generations: the first >= 410


def test_a_lane_checkpoint_resumes_alone_to_the_run_of_its_seed(tmp_path) -> None:
    problem, cfg = max_distance(), ga.Config(population_size=40, max_generations=30)
    dirs = [tmp_path / f"seed{i}" for i in range(len(KEYS))]
    first = run_lanes(ga, KEYS, problem, cfg, max_steps=9, block_steps=4, checkpoint_dirs=dirs)
    assert all(lane.stop == "max_steps" for lane in first)
    resumed = run(ga, KEYS[1], problem, cfg, max_steps=25, block_steps=4, checkpoint_dir=dirs[1])
    whole = run(ga, KEYS[1], problem, cfg, max_steps=25, block_steps=4)
    assert _bytes(resumed.state) == _bytes(whole.state)
    np.testing.assert_array_equal(resumed.history["best_f"], whole.history["best_f"])
    with pytest.raises(ValueError, match="holds a checkpoint"):
        run_lanes(ga, KEYS, problem, cfg, max_steps=9, checkpoint_dirs=dirs)


def test_bad_lane_arguments_are_named() -> None:
    problem = max_distance()
    with pytest.raises(ValueError, match="at least one key"):
        run_lanes(ga, [], problem, max_steps=3)
    with pytest.raises(ValueError, match="need 3 entries"):
        run_lanes(ga, KEYS, problem, max_steps=3, checkpoint_dirs=[None])
    with pytest.raises(ValueError, match="block_steps"):
        run_lanes(ga, KEYS, problem, max_steps=3, block_steps=0)
