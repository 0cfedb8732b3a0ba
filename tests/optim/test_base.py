"""The shared interface: BoxProblem, NaN handling, checkpoints, resume, determinism, run()."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from optim_problems import (
    D,
    cut_sphere_relaxed,
    cut_sphere_staged,
    nan_sphere,
    rastrigin,
    sphere_in,
)

from baxter_jax.optim import BoxProblem, cmaes, ga, load_state, multistart, run, save_state
from baxter_jax.optim.base import read_checkpoint, reflect_into_box

# (module, problem factory, config, total steps, interruption step)
CASES = {
    "ga": (ga, sphere_in, ga.Config(), 30, 13),
    "cmaes": (cmaes, sphere_in, cmaes.Config(), 60, 25),
    "multistart": (multistart, rastrigin, multistart.Config(iterations_per_step=2), 6, 3),
}
# Runs that restart from the relaxation's solution at step `switch`: (module, config, total
# steps, interruption step, switch); the checkpoint before the switch is resumed across it.
RELAXED = {
    "cmaes": (cmaes, cmaes.Config(max_generations=40, relaxed_fraction=0.4), 40, 15, 16),
    "multistart": (
        multistart,
        multistart.Config(line_search="wolfe", relaxed_fraction=0.5, iterations_per_step=2),
        20,
        3,
        3,
    ),
}


def _leaves_equal(a, b) -> bool:
    """Bitwise equality of two pytrees (NaN placeholders included)."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.asarray(x).dtype == np.asarray(y).dtype
        and np.asarray(x).shape == np.asarray(y).shape
        and np.asarray(x).tobytes() == np.asarray(y).tobytes()
        for x, y in zip(la, lb)
    )


def _sphere(x: jax.Array) -> jax.Array:
    return jnp.sum(x**2, axis=-1)


def test_box_problem_validation() -> None:
    lo, hi = -np.ones(3), np.ones(3)
    with pytest.raises(
        ValueError,
        match=r"lower must be < upper elementwise; at index 1: "
        r"lower=-1.0, upper=-2.0",
    ):
        BoxProblem(lo, np.array([1.0, -2.0, 1.0]), _sphere)
    with pytest.raises(ValueError, match="equal shape"):
        BoxProblem(lo, np.ones(4), _sphere)
    with pytest.raises(ValueError, match="finite"):
        BoxProblem(lo, np.array([1.0, np.inf, 1.0]), _sphere)
    with pytest.raises(ValueError, match="scale must be a"):
        BoxProblem(lo, hi, _sphere, scale=np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="names must have 3 entries"):
        BoxProblem(lo, hi, _sphere, names=("a",))
    with pytest.raises(TypeError, match="fun must be callable"):
        BoxProblem(lo, hi, 3.0)  # type: ignore[arg-type]
    p = BoxProblem(lo, hi, _sphere, scale=[2.0, 4.0, 8.0])
    assert p.dim == 3 and p.names == ()
    with pytest.raises(ValueError, match="same bounds and scale"):
        BoxProblem(lo, hi, _sphere, relaxation=p)
    with pytest.raises(TypeError, match="relaxation must be a BoxProblem without a relaxation"):
        BoxProblem(lo, hi, _sphere, relaxation=_sphere)  # type: ignore[arg-type]
    nested = BoxProblem(lo, hi, _sphere, scale=[2.0, 4.0, 8.0], relaxation=p)
    with pytest.raises(TypeError, match="without a relaxation of its own"):
        BoxProblem(lo, hi, _sphere, scale=[2.0, 4.0, 8.0], relaxation=nested)
    np.testing.assert_array_equal(p.scaled_bounds()[1], [2.0, 4.0, 8.0])


def test_eval_scaled_nan_is_inf_and_shape_checked() -> None:
    p = BoxProblem(-np.ones(2), np.ones(2), lambda x: jnp.where(x[:, 0] > 0, jnp.nan, x[:, 1]))
    f = p.eval_scaled(jnp.array([[0.5, 0.1], [-0.5, 0.2]]))
    np.testing.assert_array_equal(f, [np.inf, 0.2])
    bad = BoxProblem(-np.ones(2), np.ones(2), lambda x: x)
    with pytest.raises(ValueError, match=r"must map \(n, d\) to \(n,\)"):
        bad.eval_scaled(jnp.zeros((3, 2)))


def test_gradients_in_scaled_variables() -> None:
    scale = np.array([10.0, 0.5, 2.0])
    auto = BoxProblem(-np.ones(3), np.ones(3), _sphere, scale=scale)
    given = BoxProblem(
        -np.ones(3), np.ones(3), _sphere, scale=scale, value_and_grad=lambda x: (_sphere(x), 2 * x)
    )
    z = jnp.array([[1.0, 0.2, -0.4], [3.0, -0.1, 0.8]])
    for p in (auto, given):
        f, g = p.value_and_grad_scaled(z)
        np.testing.assert_allclose(f, _sphere(z / scale))
        np.testing.assert_allclose(g, 2 * z / scale**2)  # d/dz f(z / s) = f'(x) / s


def test_reflect_into_box() -> None:
    lo, hi = jnp.array([0.0, -1.0]), jnp.array([1.0, 3.0])
    z = jnp.array([[0.25, 2.0], [1.25, -1.5], [-0.25, 3.5], [2.75, 11.0]])
    np.testing.assert_allclose(
        reflect_into_box(z, lo, hi), [[0.25, 2.0], [0.75, -0.5], [0.25, 2.5], [0.75, 3.0]]
    )


def test_save_load_roundtrip(tmp_path: Path) -> None:
    problem = sphere_in()
    state = ga.step(ga.init(jax.random.PRNGKey(0), problem), problem)
    save_state(tmp_path / "s.npz", state)
    loaded = load_state(tmp_path / "s.npz", state)
    assert type(loaded) is type(state) and _leaves_equal(loaded, state)
    other = cmaes.init(jax.random.PRNGKey(0), problem)
    with pytest.raises(ValueError, match="has fields"):
        load_state(tmp_path / "s.npz", other)


class Interrupt(Exception):
    pass


def _killed_run(mod, key, problem, cfg, total: int, cut: int, ckpt: Path, **saves) -> Path:
    """A run that checkpoints into ``ckpt`` (every 2 steps, or as ``saves`` say) and is killed
    at step ``cut``."""

    def crash(step: int, state, record) -> None:
        if step == cut:
            raise Interrupt

    with pytest.raises(Interrupt):
        run(
            mod,
            key,
            problem,
            cfg,
            max_steps=total,
            callback=crash,
            checkpoint_dir=ckpt,
            **(saves or {"checkpoint_every": 2}),
        )
    return ckpt


@pytest.mark.parametrize("name", list(CASES))
def test_resume_is_bit_identical(name: str, tmp_path: Path) -> None:
    mod, factory, cfg, total, cut = CASES[name]
    problem, key = factory(), jax.random.PRNGKey(7)
    full = run(mod, key, problem, cfg, max_steps=total)

    ckpt = _killed_run(mod, key, problem, cfg, total, cut, tmp_path / name)
    saved = read_checkpoint(ckpt)["step"]
    assert saved == cut - cut % 2
    resumed = run(mod, key, problem, cfg, max_steps=total, checkpoint_dir=ckpt, checkpoint_every=2)
    assert _leaves_equal(resumed.state, full.state)
    assert resumed.result.fun == full.result.fun and resumed.result.n_fev == full.result.n_fev
    np.testing.assert_array_equal(resumed.result.x, full.result.x)
    for field in ("step", "best_f", "mean_f", "n_fev", "n_gev"):
        np.testing.assert_array_equal(resumed.history[field], full.history[field])
    # A checkpoint of another configuration is refused.
    with pytest.raises(ValueError, match="checkpoint in"):
        run(mod, jax.random.PRNGKey(8), problem, cfg, max_steps=total, checkpoint_dir=ckpt)


@pytest.mark.parametrize("name", list(RELAXED))
def test_resume_across_the_relaxation_restart(name: str, tmp_path: Path) -> None:
    mod, cfg, total, cut, switch = RELAXED[name]
    problem, key = cut_sphere_relaxed(), jax.random.PRNGKey(5)
    phases = []
    full = run(
        mod,
        key,
        problem,
        cfg,
        max_steps=total,
        callback=lambda step, state, record: phases.append(int(state.phase)) and None,
    )
    assert phases.index(1) + 1 == switch  # the step that restarted on the problem itself
    assert np.all(np.isinf(full.history["best_f"][: switch - 1]))

    ckpt = _killed_run(mod, key, problem, cfg, total, cut, tmp_path / name)
    saved = load_state(ckpt / "checkpoint.npz", full.state)
    assert int(saved.phase) == 0  # the checkpoint is from the relaxation stage
    resumed = run(mod, key, problem, cfg, max_steps=total, checkpoint_dir=ckpt, checkpoint_every=2)
    assert _leaves_equal(resumed.state, full.state)
    for field in ("step", "best_f", "mean_f", "n_fev", "n_gev"):
        np.testing.assert_array_equal(resumed.history[field], full.history[field])


@pytest.mark.parametrize("name", list(RELAXED))
def test_staged_functions_run_both_stages_as_the_stages_alone(name: str) -> None:
    # The same two-stage run with both stages as one traced function (one copy of the
    # objective in the step) and under by_phase's cond (one copy per stage). XLA:CPU fuses the
    # objective's reduction differently in the two programs, so values can differ in the last
    # bit (not more: the staged function is each stage's objective plus an exact 0 or the
    # penalty); the runs must switch at the same step and end at the same point to rounding.
    mod, cfg, total, _, switch = RELAXED[name]
    key = jax.random.PRNGKey(5)
    by_phase = run(mod, key, cut_sphere_relaxed(), cfg, max_steps=total, block_steps=4)
    staged = run(mod, key, cut_sphere_staged(), cfg, max_steps=total, block_steps=4)
    relaxed = np.isinf(staged.history["best_f"])  # +inf while on the relaxation
    assert np.all(relaxed[: switch - 1]) and not relaxed[-1]
    np.testing.assert_array_equal(relaxed, np.isinf(by_phase.history["best_f"]))
    for field in ("step", "n_fev", "n_gev"):
        np.testing.assert_array_equal(staged.history[field], by_phase.history[field])
    for field in ("best_f", "mean_f"):
        np.testing.assert_allclose(staged.history[field], by_phase.history[field], rtol=1e-12)
    np.testing.assert_allclose(staged.result.x, by_phase.result.x, rtol=1e-9)


def test_staged_functions_need_a_relaxation_and_two_callables() -> None:
    problem = cut_sphere_staged()
    with pytest.raises(ValueError, match="staged needs a relaxation"):
        dataclasses.replace(problem, relaxation=None)
    with pytest.raises(TypeError, match="staged must be a pair of callables"):
        dataclasses.replace(problem, staged=(problem.staged[0],))
    with pytest.raises(ValueError, match="at_stage needs a problem with staged functions"):
        cut_sphere_relaxed().at_stage(jnp.bool_(True))
    x = jnp.asarray(np.stack([problem.lower, problem.upper]))
    for relaxed, target in ((True, problem.relaxation), (False, problem)):
        stage = problem.at_stage(jnp.bool_(relaxed))
        assert stage.relaxation is None and stage.staged is None
        np.testing.assert_array_equal(stage.fun(x), target.fun(x))


@pytest.mark.parametrize("name", list(CASES))
def test_seed_determinism(name: str) -> None:
    mod, factory, cfg, total, _ = CASES[name]
    problem = factory()
    steps = min(total, 5)
    a = run(mod, jax.random.PRNGKey(11), problem, cfg, max_steps=steps)
    b = run(mod, jax.random.key(11), problem, cfg, max_steps=steps)  # typed keys work too
    c = run(mod, jax.random.PRNGKey(12), problem, cfg, max_steps=steps)
    assert _leaves_equal(a.state, b.state)
    assert not _leaves_equal(a.state, c.state)


@pytest.mark.parametrize("name", list(CASES))
def test_nan_never_best(name: str) -> None:
    mod, _, cfg, _, _ = CASES[name]
    problem = nan_sphere()
    out = run(mod, jax.random.PRNGKey(0), problem, cfg, max_steps=60)
    r = out.result
    assert np.isfinite(r.fun) and r.x[0] <= 0.0
    np.testing.assert_allclose(r.fun, float(problem.fun(jnp.asarray(r.x)[None])[0]))
    assert np.all(np.isfinite(out.history["best_f"]))
    # The best finite value is x0 = 0 (the edge of the NaN region), the others at 0.5: f = 4.
    assert 4.0 <= r.fun < 10.0


def test_all_nan_objective() -> None:
    problem = BoxProblem(-np.ones(D), np.ones(D), lambda x: jnp.full(x.shape[0], jnp.nan))
    r = run(ga, jax.random.PRNGKey(0), problem, ga.Config(max_generations=3), max_steps=5).result
    assert r.fun == np.inf and r.stopped


def test_run_history_and_arguments() -> None:
    problem = sphere_in()
    out = run(ga, jax.random.PRNGKey(0), problem, max_steps=12)
    h = out.history
    assert out.stop == "max_steps" and list(h["step"]) == list(range(1, 13))
    assert np.all(np.diff(h["best_f"]) <= 0) and np.all(h["mean_f"] >= h["best_f"])
    assert list(h["n_fev"]) == [200 * (k + 1) for k in range(1, 13)]
    assert np.all(np.diff(h["wall_s"]) >= 0)
    stop_early = run(
        ga,
        jax.random.PRNGKey(0),
        problem,
        max_steps=12,
        callback=lambda step, state, record: step == 4,
    )
    assert stop_early.stop == "callback" and len(stop_early.history["step"]) == 4
    with pytest.raises(ValueError, match="max_steps must be an integer"):
        run(ga, jax.random.PRNGKey(0), problem, max_steps=-1)


def test_step_inside_user_jit() -> None:
    problem = sphere_in()
    cfg = ga.Config(mutation_scale=0.05)  # a traced hyperparameter: no new step compilation
    state = ga.init(jax.random.PRNGKey(0), problem, cfg)
    inside = jax.jit(lambda s: ga.step(s, problem, cfg))(state)
    assert _leaves_equal(inside, ga.step(state, problem, cfg))


def test_box_points_are_inside_the_float64_box() -> None:
    """A float32 point on a bound unscales to an ulp outside the float64 box; results clip it."""
    problem = sphere_in()
    lower32 = jnp.asarray(problem.lower * problem.scale, jnp.float32)
    upper32 = jnp.asarray(problem.upper * problem.scale, jnp.float32)
    raw = np.asarray(lower32, np.float64) / problem.scale
    assert np.any(raw != problem.lower)  # the rounding this guards against
    for z in (lower32, upper32):
        x = problem.box_points(z[None])
        assert x.dtype == np.float64 and np.all((x >= problem.lower) & (x <= problem.upper))
    np.testing.assert_allclose(problem.box_points(lower32), problem.lower, rtol=1e-7, atol=0)


def test_old_option_names_are_aliases() -> None:
    """TOML files, --option values and stored runs' optimizer_config with the old names load."""
    old = {"tolfun": 1e-3, "tolx": 1e-4, "tolfun_window": 5, "bounds": "clip"}
    new = cmaes.Config(
        function_tolerance=1e-3,
        step_tolerance=1e-4,
        function_tolerance_window=5,
        bound_handling="clip",
    )
    assert cmaes.Config.from_dict(old) == new
    assert cmaes.Config.resolve_aliases(old) == {
        "function_tolerance": 1e-3,
        "step_tolerance": 1e-4,
        "function_tolerance_window": 5,
        "bound_handling": "clip",
    }
    assert multistart.Config.from_dict({"ftol": 1e-9, "xtol": 1e-8}) == multistart.Config(
        function_tolerance=1e-9, step_tolerance=1e-8
    )
    for cfg in (new, ga.Config(function_tolerance=1e-4), multistart.Config(step_tolerance=0.1)):
        assert type(cfg).from_dict(dataclasses.asdict(cfg)) == cfg
    with pytest.raises(ValueError, match="'function_tolerance' is given twice, also under its old"):
        cmaes.Config.from_dict({"tolfun": 1e-3, "function_tolerance": 1e-4})
    with pytest.raises(ValueError, match=r"unknown .*\['tol'\]"):
        multistart.Config.from_dict({"tol": 1e-3})


def test_checkpoints_by_time_land_on_block_ends_and_resume_bitwise(tmp_path: Path) -> None:
    """checkpoint_seconds=0: a save at the end of every block (and only there); a run killed
    after a block resumes from the last block end bit-identically to an uninterrupted run."""
    mod, factory, cfg, total, _ = CASES["cmaes"]
    problem, key = factory(), jax.random.PRNGKey(7)
    full = run(mod, key, problem, cfg, max_steps=total)
    saves = []
    ckpt = tmp_path / "ckpt"
    out = run(
        mod,
        key,
        problem,
        cfg,
        max_steps=total,
        checkpoint_dir=ckpt,
        checkpoint_seconds=0.0,
        block_steps=3,
        on_checkpoint=lambda history: saves.append(history["step"][-1]),
    )
    n = len(out.history["step"])
    blocks = list(range(3, n + 1, 3))
    assert saves == blocks + ([n] if n % 3 else []) + [n]  # each block's end, then the final save
    assert _leaves_equal(out.state, full.state)

    killed = _killed_run(
        mod, key, problem, cfg, total, 7, tmp_path / "killed", checkpoint_seconds=0.0, block_steps=3
    )
    assert read_checkpoint(killed)["step"] == 6  # the block that ended at step 6
    resumed = run(mod, key, problem, cfg, max_steps=total, checkpoint_dir=killed)
    assert _leaves_equal(resumed.state, full.state)
    np.testing.assert_array_equal(resumed.history["best_f"], full.history["best_f"])
    with pytest.raises(ValueError, match="checkpoint_seconds"):
        run(mod, key, problem, cfg, max_steps=total, checkpoint_seconds=-1.0)
