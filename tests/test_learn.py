"""The amortized trajectory policy (baxter_jax.studies.learn) on tiny configs."""

import dataclasses
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from baxter_jax import Move, learn, params
from baxter_jax.cli.app import main
from baxter_jax.energy import constrained_objective

ROOT = Path(__file__).resolve().parents[1]
HELDOUT_FIELDS = {
    "start_deg",
    "end_deg",
    "t_final_s",
    "B",
    "C",
    "energy_J",
    "optimum_energy_J",
    "gap_percent",
    "feasible",
}


def tiny(**train) -> learn.LearnConfig:
    """A config that trains and evaluates in seconds (21 samples for the gradients)."""
    return learn.LearnConfig(
        policy=learn.PolicyConfig(hidden=(8,), heads=1),
        train=learn.TrainConfig(
            **{
                "steps": 16,
                "batch_size": 8,
                "learning_rate": 1e-2,
                "warmup_steps": 2,
                "n_samples": 21,
                "checkpoint_every": 8,
                **train,
            }
        ),
        heldout=learn.HeldoutConfig(
            n_moves=3,
            starts=2,
            relaxed_iterations=3,
            strict_iterations=4,
            reference_moves=0,
            box_comparison_moves=0,
        ),
    )


@pytest.mark.parametrize("box", learn.BOXES)
def test_policy_outputs_stay_strictly_inside_the_box(box):
    config = dataclasses.replace(tiny(), policy=learn.PolicyConfig(hidden=(8, 8), box=box, heads=1))
    policy = learn.policy_of(config)
    net = policy.init(jax.random.PRNGKey(1), jnp.float32)
    # huge weights drive the sigmoids into saturation in both directions
    net = jax.tree.map(lambda x: 1e3 * jax.random.normal(jax.random.PRNGKey(2), x.shape), net)
    moves = config.moves.sample(jax.random.PRNGKey(3), 512, jnp.float32)
    moves = Move(
        moves.start_deg,
        moves.end_deg,
        moves.t_final_s.at[:2].set(jnp.array([6.0, 14.0], jnp.float32)),
    )
    u_B, u_C = policy.units(net, moves)
    for u in (u_B, u_C):
        assert bool(jnp.all((u > 0) & (u < 1)))
        assert float(jnp.min(jnp.minimum(u, 1 - u))) >= 0.9 * learn.INSIDE_MARGIN
    assert float(jnp.max(jnp.maximum(u_B, u_C))) > 0.999  # saturated: the margin was tested
    B, C = policy(net, moves)
    b_lo, b_hi, c_lo, c_hi = params.box_bounds("paper")
    assert np.all((np.asarray(C) > c_lo) & (np.asarray(C) < c_hi))
    ratio = (12.0 / moves.t_final_s[:, None]) ** C
    lo, hi = {
        "normalized": (b_lo * ratio, b_hi * ratio),
        "study": (b_lo, b_hi),
        "hull": (b_lo * jnp.minimum(ratio, 1), b_hi * jnp.maximum(ratio, 1)),
    }[box]
    margin = 1e-6 * np.asarray(hi)  # float32 rounding of the bounds computed here
    assert np.all((np.asarray(B) > lo + margin) & (np.asarray(B) < hi - margin))
    back = learn.box_units(B, C, moves.t_final_s, box)
    np.testing.assert_allclose(back[1], u_C, atol=1e-5)
    np.testing.assert_allclose(back[0], u_B, atol=1e-3)


def test_training_reduces_the_objective():
    config = tiny()
    policy = learn.policy_of(config)
    ev = learn.evaluator_for(config, config.train.n_samples)
    loss = jax.jit(learn.training_loss(policy, ev, config.train.penalty_weight_J))
    moves = learn.heldout_moves(
        dataclasses.replace(config, heldout=learn.HeldoutConfig(n_moves=64))
    )
    before = float(loss(policy.init(jax.random.PRNGKey(0)), moves))
    state = learn.train(config)
    after = float(loss(state["net"], moves))
    assert np.all(np.isfinite(state["loss_J"]))
    assert after < 0.9 * before, (before, after)


@pytest.mark.parametrize(("output", "noise"), [("sigmoid", 0.3), ("clip", 0.05)])
def test_loss_gradient_matches_central_differences_float64(output, noise):
    config = dataclasses.replace(
        tiny(n_samples=11),
        dtype="float64",
        policy=learn.PolicyConfig(hidden=(3,), output=output, heads=1),
    )
    policy = learn.policy_of(config)
    ev = learn.evaluator_for(config, config.train.n_samples)
    loss = jax.jit(learn.training_loss(policy, ev, config.train.penalty_weight_J))
    net = policy.init(jax.random.PRNGKey(4), jnp.float64)
    keys = iter(jax.random.split(jax.random.PRNGKey(5), 8))
    net = jax.tree.map(lambda x: x + noise * jax.random.normal(next(keys), x.shape, x.dtype), net)
    moves = config.moves.sample(jax.random.PRNGKey(6), 4, jnp.float64)
    v = policy.raw_units(net, moves)
    # inside the box the straight-through clip is the identity: its gradient is the true one
    assert bool(jnp.all((v > learn.INSIDE_MARGIN) & (v < 1 - learn.INSIDE_MARGIN)))
    flat, unravel = jax.flatten_util.ravel_pytree(net)
    grad = np.asarray(jax.flatten_util.ravel_pytree(jax.grad(loss)(net, moves))[0])
    f = jax.jit(lambda v: loss(unravel(v), moves))
    h = 1e-6
    eye = np.eye(flat.size)
    fd = np.array([(f(flat + h * e) - f(flat - h * e)) / (2 * h) for e in eye])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(fd)))
    assert np.max(np.abs(grad)) > 0


def test_resume_equals_an_uninterrupted_run(tmp_path):
    config = tiny()
    whole = learn.train(config, tmp_path / "whole")
    (tmp_path / "part").mkdir()
    part = learn.train(config, tmp_path / "part", max_steps=8)
    assert int(part["step"]) == 8 and np.isnan(part["loss_J"][8:]).all()
    resumed = learn.train(config, tmp_path / "part")
    assert int(resumed["step"]) == 16
    for a, b in zip(jax.tree.leaves(whole["net"]), jax.tree.leaves(resumed["net"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(whole["opt"]), jax.tree.leaves(resumed["opt"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(whole["loss_J"], resumed["loss_J"])


def test_clip_output_reaches_a_bound_and_its_excess_is_penalized():
    config = tiny()
    policy = learn.policy_of(config)
    net = policy.init(jax.random.PRNGKey(0))
    net["layers"][-1]["b"] = net["layers"][-1]["b"].at[0].set(2.0).at[7].set(-1.0)
    moves = config.moves.sample(jax.random.PRNGKey(1), 5, jnp.float32)
    u_B, u_C = policy.units(net, moves)
    np.testing.assert_array_equal(np.asarray(u_B[:, 0]), np.float32(1 - learn.INSIDE_MARGIN))
    np.testing.assert_array_equal(np.asarray(u_C[:, 0]), np.float32(learn.INSIDE_MARGIN))
    np.testing.assert_array_equal(np.asarray(u_B[:, 1:]), np.float32(0.5))
    ev = learn.evaluator_for(config, config.train.n_samples)
    plain = learn.training_loss(policy, ev, 100.0)(net, moves)
    with_excess = learn.training_loss(policy, ev, 100.0, excess_weight_J=10.0)(net, moves)
    # v = 2.5 and -0.5: excess 1.5 and 0.5 beyond the box, 10 J x (1.5^2 + 0.5^2) per move
    assert float(with_excess - plain) == pytest.approx(25.0, rel=1e-5)


def test_distillation_regresses_on_solutions_from_the_box_centre_and_resumes(tmp_path):
    config = tiny(distill_moves=6, distill_steps=10, distill_iterations=5, steps=14)
    targets = learn.distillation_set(config)
    ev = learn.evaluator_for(config, params.N_SAMPLES)
    moves = Move(*(jnp.asarray(targets[k]) for k in ("start_deg", "end_deg", "t_final_s")))
    centre = ev.objective(
        *learn.box_coefficients(
            jnp.full((6, 7), 0.5), jnp.full((6, 7), 0.5), moves.t_final_s, "hull"
        ),
        moves,
    )
    # the solver improves on (or keeps) its starting point, the box centre, on every move
    assert np.all(targets["objective_J"] <= np.asarray(centre) + 1e-4)
    assert np.any(targets["objective_J"] < np.asarray(centre) - 1e-3)
    policy = learn.policy_of(config)
    regress = learn.distillation_loss(policy)
    before = float(regress(policy.init(jax.random.PRNGKey(0)), moves, jnp.asarray(targets["u"])))
    whole = learn.train(config, tmp_path / "whole")
    (tmp_path / "part").mkdir()
    learn.train(config, tmp_path / "part", max_steps=4)  # killed inside the distillation
    assert (tmp_path / "part" / "checkpoint" / "distill.npz").is_file()
    resumed = learn.train(config, tmp_path / "part")
    for a, b in zip(jax.tree.leaves(whole["net"]), jax.tree.leaves(resumed["net"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(whole["loss_J"], resumed["loss_J"])
    after = learn.train(config, max_steps=10)  # distillation phase only
    assert float(regress(after["net"], moves, jnp.asarray(targets["u"]))) < before


def load_benchmark(name: str):
    """A script of benchmarks/ as a module (they are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_tiny_toml(path: Path) -> Path:
    text = (ROOT / "experiments" / "learn.toml").read_text()
    text = text[: text.index("[quick]")] + (
        '[quick]\nname = "tiny"\n[quick.policy]\nhidden = [8]\nheads = 2\n'
        "[quick.train]\nsteps = 16\nbatch_size = 8\nlearning_rate = 3e-2\nwarmup_steps = 2\n"
        "n_samples = 21\ncheckpoint_every = 8\n"
        "[quick.heldout]\nn_moves = 3\nstarts = 2\nrelaxed_iterations = 3\n"
        "strict_iterations = 4\nreference_moves = 0\nbox_comparison_moves = 0\n"
        "refine_iterations = 2\n"
    )
    path.write_text(text)
    return path


def test_cli_quick_end_to_end(tmp_path, capsys):
    config = write_tiny_toml(tmp_path / "learn.toml")
    out = tmp_path / "run"
    assert main(["learn", str(config), "--quick", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for name in (
        "config.json",
        "params.npz",
        "training.csv",
        "heldout.json",
        "summary.json",
        "training_curve.png",
        "gap_histogram.png",
        "checkpoint/train_state.npz",
    ):
        assert (out / name).is_file(), name
    rows = json.loads((out / "heldout.json").read_text())
    assert isinstance(rows, list) and len(rows) == 3
    for row in rows:
        assert HELDOUT_FIELDS <= set(row)
        assert len(row["B"]) == len(row["C"]) == 7 and isinstance(row["feasible"], bool)
        expected = 100 * (row["energy_J"] - row["optimum_energy_J"]) / row["optimum_energy_J"]
        assert row["gap_percent"] == pytest.approx(expected)
        if row["feasible"]:  # the policy's output is one of the optimum's candidates
            assert row["gap_percent"] >= -1e-4
        if row["refined_feasible"]:  # and so is its refinement: the best point known
            assert row["optimum_feasible"] and row["refined_gap_percent"] >= 0.0
            assert row["optimum_energy_J"] <= row["refined_energy_J"]
    # B and C are the study's convention: re-evaluating them at 1201 samples gives energy_J
    ev = learn.evaluator_for(learn.load_config(config, quick=True), params.N_SAMPLES)
    move = Move(
        *(jnp.asarray(rows[0][k], jnp.float32) for k in ("start_deg", "end_deg", "t_final_s"))
    )
    for prefix in ("", "refined_"):  # the policy's chosen head, and its refinement
        energy = ev.energy(
            jnp.asarray(rows[0][prefix + "B"]), jnp.asarray(rows[0][prefix + "C"]), move
        )
        assert float(energy) == pytest.approx(rows[0][prefix + "energy_J"], rel=1e-5)
    assert all(row["head"] in (0, 1) for row in rows)
    assert sum(summary["heldout"]["moves_per_head"]) == 3
    assert summary["config"]["name"] == "tiny" and summary["training"]["steps"] == 16
    assert summary["heldout"]["timings_s"]["policy_inference_per_move"] > 0
    assert "versions" in summary["run_info"]
    policy, net, loaded = learn.load_policy(out)
    assert policy.config.heads == 2
    B, _ = learn.solver(policy, learn.evaluator_for(loaded, loaded.train.n_samples))(net, move)
    np.testing.assert_allclose(np.asarray(B), rows[0]["B"], rtol=1e-6)
    assert summary["heldout"]["refined"]["iterations"] == 2
    assert summary["heldout"]["refined"]["heads"] == "all"  # the default: every head refined
    won = summary["heldout"]["optimum_lane_won"]
    assert sum(won.values()) == 3 and "refined_policy" in won
    assert summary["heldout"]["timings_s"]["refined_policy_and_report_per_move"] > 0
    assert main(["learn", str(config), "--quick", "--out", str(out)]) == 2  # not overwritten
    assert "already holds a run; continue it with --resume" in capsys.readouterr().err
    # benchmarks/learn_refine.py judges the run's refinement again: its own row reproduces it
    refine = load_benchmark("learn_refine")
    argv = ["--policy", str(out), "--refine", "2", "--heads", "all", "--out", str(tmp_path / "r")]
    assert refine.main(argv) == 0
    (row,) = json.loads((tmp_path / "r").read_text())["rows"]
    assert row["refine_heads"] == "all" and row["moves"] == 3
    assert row["max_rel_diff_to_the_runs_refined_energy"] <= 1e-6
    assert row["gap_median_percent"] >= 0.0  # to the best point known, the variant among them


def test_config_validation_names_the_key(tmp_path):
    with pytest.raises(ValueError, match=r"train\.batch_size"):
        learn.TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match=r"policy\.box"):
        learn.PolicyConfig(box="stretched")
    with pytest.raises(ValueError, match=r"moves\.t_final_max_s"):
        learn.MoveDistribution(t_final_min_s=10.0, t_final_max_s=8.0)
    with pytest.raises(ValueError, match=r"train\.warmup_steps"):
        learn.TrainConfig(steps=10, warmup_steps=10)
    with pytest.raises(ValueError, match=r"heldout\.lr.*unknown key"):
        learn.LearnConfig.from_dict({"heldout": {"lr": 0.1}})
    with pytest.raises(ValueError, match=r"train\.distill_steps"):
        learn.TrainConfig(distill_moves=8)
    with pytest.raises(ValueError, match=r"policy\.output"):
        learn.PolicyConfig(output="tanh")
    with pytest.raises(ValueError, match=r"policy\.heads"):
        learn.PolicyConfig(heads=0)
    with pytest.raises(ValueError, match=r"policy\.heads.*distillation"):
        learn.LearnConfig.from_dict(
            {"policy": {"heads": 2}, "train": {"distill_moves": 8, "distill_steps": 400}}
        )
    with pytest.raises(ValueError, match=r"heldout\.refine_iterations"):
        learn.HeldoutConfig(refine_iterations=-1)
    with pytest.raises(ValueError, match=r"config: epochs: unknown key"):
        learn.LearnConfig.from_dict({"epochs": 3})
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nlearning_rate = -1.0\n")
    with pytest.raises(ValueError, match=r"train\.learning_rate"):
        learn.load_config(bad)
    with pytest.raises(ValueError, match=r"quick"):
        learn.load_config(bad, quick=True)
    full = learn.load_config(ROOT / "experiments" / "learn.toml")
    assert full == learn.LearnConfig()  # the TOML spells out the defaults
    assert full.heldout.n_moves >= 100


def test_docs_example_runs(monkeypatch):
    text = (ROOT / "docs" / "learning.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)
    assert blocks, "docs/learning.md has no python example"
    small = tiny()
    monkeypatch.setattr(learn, "load_config", lambda *args, **kwargs: small)
    monkeypatch.chdir(ROOT)
    for block in blocks:
        exec(compile(block, "docs/learning.md", "exec"), {})  # noqa: S102 (the docs' own code)


def heads_config(k: int, **heldout) -> learn.LearnConfig:
    config = tiny()
    return dataclasses.replace(
        config,
        policy=learn.PolicyConfig(hidden=(8,), heads=k),
        heldout=dataclasses.replace(config.heldout, **heldout),
    )


def noisy_net(policy, seed: int, scale: float = 0.5):
    net = policy.init(jax.random.PRNGKey(seed))
    keys = iter(jax.random.split(jax.random.PRNGKey(seed + 1), 8))
    return jax.tree.map(lambda x: x + scale * jax.random.normal(next(keys), x.shape), net)


def per_head_objectives(policy, net, moves, ev) -> tuple[np.ndarray, np.ndarray]:
    """(M, K) each head's constrained objective and feasibility, one head at a time."""
    v = np.asarray(policy.raw_candidates(net, moves))
    cols, ok = [], []
    for k in range(v.shape[1]):
        u = np.clip(v[:, k], learn.INSIDE_MARGIN, 1 - learn.INSIDE_MARGIN)
        B, C = learn.box_coefficients(
            jnp.asarray(u[:, :7]), jnp.asarray(u[:, 7:]), moves.t_final_s, policy.config.box
        )
        cols.append(np.asarray(ev.objective(B, C, moves)))
        ok.append(np.asarray(ev.report(B, C, moves).feasible))
    return np.stack(cols, axis=1), np.stack(ok, axis=1)


def ranked_best(objective: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    """Index of the best candidate: feasible first, then the lowest objective."""
    order = [
        min(range(len(f)), key=lambda k: (not ok[k], f[k])) for f, ok in zip(objective, feasible)
    ]
    return np.array(order)


def test_heads_train_on_their_best_candidate_and_the_solver_picks_it():
    config = heads_config(3)
    policy = learn.policy_of(config)
    ev = learn.evaluator_for(config, config.train.n_samples)
    net = noisy_net(policy, 10)
    moves = config.moves.sample(jax.random.PRNGKey(12), 24, jnp.float32)
    f, ok = per_head_objectives(policy, net, moves, ev)
    assert len(set(np.argmin(f, 1).tolist())) > 1  # the heads differ: several win somewhere
    for eps in (0.0, 0.3):
        loss = learn.training_loss(policy, ev, config.train.penalty_weight_J, wta_epsilon=eps)
        expected = np.mean((1 - eps) * f.min(1) + eps * f.mean(1))
        assert float(loss(net, moves)) == pytest.approx(expected, rel=1e-5)
    # eps = 0: a head that wins no move gets no gradient on its own output weights
    (loser,) = set(range(3)) - set(np.argmin(f[:4], 1).tolist()) or {None}
    if loser is not None:
        few = jax.tree.map(lambda x: x[:4], moves)
        grad = jax.grad(learn.training_loss(policy, ev, config.train.penalty_weight_J))(net, few)
        w = np.asarray(grad["layers"][-1]["w"]).reshape(8, 3, 14)
        assert np.all(w[:, loser] == 0) and np.any(w != 0)
    B, C = learn.solver(policy, ev)(net, moves)
    B_k, C_k = policy.candidates(net, moves)
    pick = ranked_best(f, ok)
    np.testing.assert_array_equal(np.asarray(B), np.asarray(B_k)[np.arange(24), pick])
    np.testing.assert_array_equal(np.asarray(C), np.asarray(C_k)[np.arange(24), pick])
    with pytest.raises(ValueError, match=r"3 heads.*learn\.solver"):
        policy(net, moves)


def test_policy_report_looks_again_on_the_fine_grid_where_the_coarse_choice_fails():
    config = heads_config(4)
    policy = learn.policy_of(config)
    coarse, fine = learn.evaluator_for(config, 5), learn.evaluator_for(config, 101)
    net = noisy_net(policy, 30, scale=1.0)
    n = 64
    moves = config.moves.sample(jax.random.PRNGKey(31), n, jnp.float32)
    f, ok = per_head_objectives(policy, net, moves, fine)  # one head at a time, on the host
    fine_pick = ranked_best(f, ok)
    fine_ok = ok[np.arange(n), fine_pick]
    B_k = np.asarray(policy.candidates(net, moves)[0])
    runs = {
        frac: jax.jit(learn.policy_report(policy, coarse, fine, fallback_fraction=frac))(net, moves)
        for frac in (0.0, 2 / n, 1.0)
    }
    B0, _, r0 = runs[0.0]
    B1, C1, r1 = runs[1.0]
    first_ok = np.asarray(r0.feasible)
    assert first_ok.sum() < fine_ok.sum()  # 5 samples pick heads that break a limit in between
    # the report is the fine report of the trajectories returned
    again = jax.jit(fine.report)(B1, C1, moves)
    np.testing.assert_allclose(np.asarray(r1.energy_J), np.asarray(again.energy_J), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(r1.feasible), np.asarray(again.feasible))
    # feasible wherever the fine choice is; a feasible coarse choice is kept, the others
    # become the fine choice
    np.testing.assert_array_equal(np.asarray(r1.feasible), fine_ok)
    np.testing.assert_array_equal(np.asarray(B1)[first_ok], np.asarray(B0)[first_ok])
    np.testing.assert_allclose(
        np.asarray(B1)[~first_ok], B_k[np.arange(n), fine_pick][~first_ok], rtol=1e-6
    )
    # a capacity of 2: the first two moves whose coarse choice fails, no other
    B2, _, r2 = runs[2 / n]
    first = np.flatnonzero(~first_ok)[:2]
    changed = np.flatnonzero(np.any(np.asarray(B2) != np.asarray(B0), axis=1))
    assert set(changed.tolist()) <= set(first.tolist())
    np.testing.assert_array_equal(np.asarray(r2.feasible)[first], fine_ok[first])
    with pytest.raises(ValueError, match=r"fallback_fraction must be in \[0, 1\], got 2"):
        learn.policy_report(policy, coarse, fine, fallback_fraction=2)
    square = jax.tree.map(lambda x: x.reshape((8, 8) + x.shape[1:]), moves)
    with pytest.raises(ValueError, match=r"moves of shape \(n,\), got t_final_s of shape \(8, 8\)"):
        learn.policy_report(policy, coarse, fine)(net, square)


def test_solver_refines_any_batch_shape_and_one_head_is_the_policy():
    config = tiny()
    policy = learn.policy_of(config)
    ev = learn.evaluator_for(config, config.train.n_samples)
    net = noisy_net(policy, 20, scale=0.3)
    moves = config.moves.sample(jax.random.PRNGKey(21), 6, jnp.float32)
    moves = jax.tree.map(lambda x: x.reshape((2, 3) + x.shape[1:]), moves)  # leading (2, 3)
    B0, C0 = jax.jit(learn.solver(policy, ev))(net, moves)
    B, C = jax.jit(policy)(net, moves)
    np.testing.assert_array_equal(np.asarray(B0), np.asarray(B))
    np.testing.assert_array_equal(np.asarray(C0), np.asarray(C))
    B1, C1 = jax.jit(learn.solver(policy, ev, 25, learning_rate=0.02))(net, moves)
    assert B1.shape == C1.shape == (2, 3, 7)
    # the start and the refined trajectory of every move, judged in one compiled call each
    B01, C01 = jnp.stack([B0, B1]), jnp.stack([C0, C1])  # (2, 2, 3, 7)
    before, after = np.asarray(jax.jit(ev.objective)(B01, C01, moves))
    assert np.all(after < before), (before, after)
    # with a final check the refinement is kept where it ranks above its start at 1201 samples
    final = learn.evaluator_for(config, params.N_SAMPLES)
    kept = jax.jit(learn.solver(policy, ev, 25, learning_rate=0.02, final_evaluator=final))
    B2, _ = kept(net, moves)
    report = jax.jit(final.report)(B01, C01, moves)
    f = np.asarray(constrained_objective(report, params.PENALTY_WEIGHT_J)).reshape(2, 6).T
    pick = ranked_best(f, np.asarray(report.feasible).reshape(2, 6).T)
    expected = np.asarray(B01).reshape(2, 6, 7)[pick, np.arange(6)]
    np.testing.assert_allclose(np.asarray(B2).reshape(6, 7), expected, rtol=1e-6)
    u_B, u_C = learn.box_units(B1, C1, moves.t_final_s, "hull")
    assert np.all((np.asarray(u_B) >= -1e-4) & (np.asarray(u_B) <= 1 + 1e-4))
    assert np.all((np.asarray(u_C) >= 0) & (np.asarray(u_C) <= 1))


def test_solver_refining_every_head_keeps_the_best_of_the_heads_and_their_refinements():
    """refine_heads="all" against one head at a time: each head refined alone (projected Adam is
    per lane), the 2K candidates ranked in numpy at the final grid; never worse than refining
    the chosen head only, whose two candidates are among them."""
    config = heads_config(3)
    policy = learn.policy_of(config)
    ev = learn.evaluator_for(config, config.train.n_samples)
    final = learn.evaluator_for(config, 101)
    net = noisy_net(policy, 40, scale=1.0)
    moves = config.moves.sample(jax.random.PRNGKey(41), 12, jnp.float32)
    kw = {"learning_rate": 0.02, "final_evaluator": final}
    B, C = jax.jit(learn.solver(policy, ev, 15, refine_heads="all", **kw))(net, moves)
    assert B.shape == C.shape == (12, 7)
    u = np.asarray(policy.to_units(policy.raw_candidates(net, moves)))  # (12, 3, 14)
    alone = jax.jit(lambda v: learn.projected_adam(ev, v, moves, 15, learning_rate=0.02))
    refined = np.stack([np.asarray(alone(jnp.asarray(u[:, k]))) for k in range(3)], axis=1)
    candidates = jnp.asarray(np.concatenate([u, refined], axis=1))  # (12, 6, 14)
    t_f = moves.t_final_s[:, None]
    B_c, C_c = learn.box_coefficients(candidates[..., :7], candidates[..., 7:], t_f, "hull")
    lanes = Move(moves.start_deg[:, None], moves.end_deg[:, None], t_f)
    report = jax.jit(final.report)(B_c, C_c, lanes)
    f = np.asarray(constrained_objective(report, params.PENALTY_WEIGHT_J))
    ok = np.asarray(report.feasible)
    pick = ranked_best(f, ok)
    assert np.any(pick >= 3) and len(set((pick % 3).tolist())) > 1  # refinements of several heads
    # the same candidate (the nearest of the 6), equal to float32 rounding over 15 Adam steps
    x, x_c = np.concatenate([B, C], -1), np.concatenate([B_c, C_c], -1)
    nearest = np.argmin(np.abs(np.log(x_c / x[:, None])).max(-1), axis=1)
    np.testing.assert_array_equal(nearest, pick)
    np.testing.assert_allclose(x, x_c[np.arange(12), pick], rtol=5e-4)
    # the chosen head refined alone is never ranked above it
    B1, C1 = jax.jit(learn.solver(policy, ev, 15, **kw))(net, moves)
    r_all, r_one = (jax.jit(final.report)(b, c, moves) for b, c in ((B, C), (B1, C1)))
    key = [
        (~np.asarray(r.feasible)) * learn.INFEASIBLE_J
        + np.asarray(constrained_objective(r, params.PENALTY_WEIGHT_J))
        for r in (r_all, r_one)
    ]
    assert np.all(key[0] <= key[1] * (1 + 1e-6)), key
    with pytest.raises(
        ValueError, match=r"refine_heads must be one of \['all', 'best'\], got 'some'"
    ):
        learn.solver(policy, ev, 15, refine_heads="some")
    with pytest.raises(ValueError, match=r"heldout\.refine_heads"):
        learn.HeldoutConfig(refine_heads="some")


def test_learn_valleys_groups_moves_by_their_far_coordinates(tmp_path):
    """benchmarks/learn_valleys.py on held-out rows built with known distances: move i has i of
    its 14 unit coordinates 0.3 of the box away from the optimum's, the others 0.05."""
    valleys = load_benchmark("learn_valleys")
    config = learn.LearnConfig()
    (tmp_path / "config.json").write_text(json.dumps({"config": config.to_dict()}))
    rows = []
    for i, t_f in enumerate((6.5, 9.0, 13.0)):
        u_opt = np.full(14, 0.4)
        u_pol = u_opt + np.where(np.arange(14) < i, 0.3, 0.05)
        row = {"t_final_s": t_f, "feasible": True, "optimum_feasible": True}
        for prefix, u in (("", u_pol), ("optimum_", u_opt)):
            B, C = learn.box_coefficients(
                jnp.asarray(u[:7]), jnp.asarray(u[7:]), jnp.asarray(t_f), config.policy.box
            )
            row[prefix + "B"], row[prefix + "C"] = np.asarray(B).tolist(), np.asarray(C).tolist()
        row.update(gap_percent=float(i), refined_gap_percent=0.5 * i, refined_feasible=True)
        rows.append(row)
    (tmp_path / "heldout.json").write_text(json.dumps(rows))
    out = tmp_path / "valleys.json"
    assert valleys.main(["--policy", str(tmp_path), "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert [g["far_coordinates"] for g in record["groups"]] == [0, 1, 2]
    assert [g["mean_gap_percent"] for g in record["groups"]] == [0.0, 1.0, 2.0]
    assert [g["mean_refined_gap_percent"] for g in record["groups"]] == [0.0, 0.5, 1.0]
    np.testing.assert_allclose(record["mean_distance_per_coordinate"][2:], 0.05, atol=1e-5)
