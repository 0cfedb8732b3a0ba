"""The JAX API with the move as a traced input: same numbers as a fixed Task, gradients with
respect to the move against central finite differences (float64), one compilation for many
moves, the validity mask, the constraint vector and the flat columns."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_coefficients, rel_err

from baxter_jax import (
    Evaluator,
    Move,
    Task,
    constrained_objective,
    constraint_vector,
    params,
    valid_inputs,
)
from baxter_jax.util.compilation import count_compilations

N = 121  # time samples: enough for identities that hold at any grid


@pytest.fixture(scope="module")
def ev():
    return Evaluator(Task(n_samples=N), dtype="float64")


def random_moves(rng, n: int) -> Move:
    """n moves with end points inside the joint ranges shrunk by 10 % and t_f in [6, 14] s."""
    lo, hi = (np.array(v) for v in zip(*params.JOINT_RANGE_DEG, strict=True))
    margin = 0.1 * (hi - lo)
    start = rng.uniform(lo + margin, hi - margin, (n, 7))
    end = rng.uniform(lo + margin, hi - margin, (n, 7))
    return Move(jnp.asarray(start), jnp.asarray(end), jnp.asarray(rng.uniform(6.0, 14.0, n)))


@pytest.mark.parametrize("time_block", [None, 16])
def test_traced_moves_equal_fixed_tasks(rng, time_block):
    """A batch of traced moves gives each move's own Evaluator(Task) numbers (vectorized and
    time-loop paths)."""
    kwargs = {"dtype": "float64", "time_block": time_block}
    ev = Evaluator(Task(n_samples=N), **kwargs)
    moves = random_moves(rng, 3)
    B, C = random_coefficients(rng, 3)
    batched = ev.report(B, C, moves)
    for i in range(3):
        task = Task(
            tuple(np.asarray(moves.start_deg[i])),
            tuple(np.asarray(moves.end_deg[i])),
            float(moves.t_final_s[i]),
            N,
        )
        ref = Evaluator(task, **kwargs).report(B[i], C[i])
        for name, got, want in zip(ref._fields, batched, ref, strict=True):
            if got.dtype == bool:
                assert bool(got[i]) == bool(want), name
            else:
                assert rel_err(got[i], want) < 1e-12, name


def test_study_move_as_arrays_equals_the_default_task(ev, rng):
    B, C = random_coefficients(rng, 5)
    got, want = ev.report(B, C, ev.move()), ev.report(B, C)
    assert rel_err(got.energy_J, want.energy_J) < 1e-12
    assert rel_err(got.peak_abs_torque_Nm, want.peak_abs_torque_Nm) < 1e-12


def test_moves_broadcast_against_coefficients(ev, rng):
    """One coefficient set over a (2, 3) batch of moves, and a (2, 3) batch of sets on one move."""
    moves = random_moves(rng, 6)
    moves = jax.tree_util.tree_map(lambda a: a.reshape((2, 3) + a.shape[1:]), moves)
    B, C = (np.asarray(v) for v in params.COEFFICIENT_SETS["nominal"])
    assert ev.energy(B, C, moves).shape == (2, 3)
    Bs, Cs = random_coefficients(rng, 6)
    assert ev.energy(Bs.reshape(2, 3, 7), Cs.reshape(2, 3, 7), ev.move()).shape == (2, 3)
    q = ev.joint_states(B, C, moves)[0]
    assert q.shape == (2, 3, N, 7)
    np.testing.assert_allclose(np.rad2deg(q[..., 0, :]), moves.start_deg, atol=1e-12)


def _central_difference(f, x: np.ndarray, h: float) -> np.ndarray:
    out = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        out[idx] = (f(x + e) - f(x - e)) / (2 * h)
    return out


def test_gradients_with_respect_to_the_move_match_finite_differences(ev, rng):
    """d(objective)/d(start, end, t_f) by reverse and forward mode vs central differences."""
    move = random_moves(rng, 1)
    move = jax.tree_util.tree_map(lambda a: a[0], move)
    B, C = (np.asarray(v) for v in params.COEFFICIENT_SETS["nominal"])

    def objective(start, end, t_f):
        return ev.objective(B, C, Move(start, end, t_f))

    args = (move.start_deg, move.end_deg, move.t_final_s)
    reverse = jax.grad(objective, argnums=(0, 1, 2))(*args)
    forward = jax.jacfwd(objective, argnums=(0, 1, 2))(*args)
    f = jax.jit(objective)
    fd = [
        _central_difference(lambda s: float(f(s, args[1], args[2])), np.asarray(args[0]), 1e-4),
        _central_difference(lambda e: float(f(args[0], e, args[2])), np.asarray(args[1]), 1e-4),
        _central_difference(lambda t: float(f(args[0], args[1], t)), np.asarray(args[2]), 1e-5),
    ]
    for name, r, fw, d in zip(("start", "end", "t_f"), reverse, forward, fd, strict=True):
        assert rel_err(r, d) < 1e-6, name
        assert rel_err(fw, r) < 1e-10, name


def test_ten_moves_compile_once(ev, rng):
    energy = jax.jit(ev.energy)
    B, C = (jnp.asarray(v) for v in params.COEFFICIENT_SETS["nominal"])
    moves = random_moves(rng, 10)
    moves = [jax.tree_util.tree_map(lambda a, i=i: a[i], moves) for i in range(10)]
    jax.block_until_ready(moves)
    with count_compilations() as compiled:
        energies = [float(energy(B, C, m)) for m in moves]
    # One program for ten moves: compiled once, or loaded once from the persistent
    # compilation cache that an earlier test in the same process filled.
    assert compiled.count + compiled.cache_hits == 1, compiled
    assert len(set(energies)) == 10 and all(np.isfinite(energies))


def test_validity_mask(ev):
    B, C = (np.array(v) for v in params.COEFFICIENT_SETS["nominal"])
    move = ev.move()
    assert bool(valid_inputs(B, C, move))
    bad_B, bad_C = B.copy(), C.copy()
    bad_B[2], bad_C[4] = 0.0, 1.5
    end = np.array(params.END_DEG)
    end[0] = params.JOINT_RANGE_DEG[0][1] + 1.0
    cases = [
        (bad_B, C, move),
        (B, bad_C, move),
        (B, C, Move(move.start_deg, jnp.asarray(end), move.t_final_s)),
        (B, C, Move(move.start_deg, move.end_deg, jnp.asarray(-1.0))),
        (B, C, Move(move.start_deg, move.end_deg, jnp.asarray(np.nan))),
    ]
    assert not any(bool(jax.jit(valid_inputs)(*case)) for case in cases)
    stacked = valid_inputs(np.stack([B, bad_B]), np.stack([C, C]), move)
    assert stacked.tolist() == [True, False]


def test_constraint_vector_and_objective(ev):
    """g <= 0 exactly where the flags hold; the objective is the energy there, larger elsewhere."""
    corner = (np.array(params.B_MIN), np.array(params.C_MIN))  # ends short at t_f
    B = np.stack([np.array(params.COEFFICIENT_SETS["nominal"][0]), corner[0]])
    C = np.stack([np.array(params.COEFFICIENT_SETS["nominal"][1]), corner[1]])
    report = ev.report(B, C)
    g = np.asarray(constraint_vector(report))
    assert g.shape == (2, 21)
    j = params.N_JOINTS
    for k, flag in enumerate(("torque_limit_ok", "velocity_limit_ok", "arrival_ok")):
        np.testing.assert_array_equal(
            np.all(g[:, k * j : (k + 1) * j] <= 0, axis=-1), getattr(report, flag)
        )
    objective = np.asarray(constrained_objective(report))
    assert report.feasible.tolist() == [True, False]
    assert objective[0] == float(report.energy_J[0]) and objective[1] > float(report.energy_J[1])
    np.testing.assert_array_equal(objective, ev.objective(B, C))


def test_to_columns_is_flat(ev, rng):
    B, C = random_coefficients(rng, 6)
    columns = ev.evaluate(B.reshape(2, 3, 7), C.reshape(2, 3, 7)).to_columns()
    assert all(v.shape == (6,) for v in columns.values())
    joints = params.JOINT_NAMES
    expected = {"energy_J", "torque_limit_ok", "velocity_limit_ok", "arrival_ok", "feasible"}
    for name in ("energy_J", "peak_abs_torque_Nm", "peak_abs_velocity_rad_s", "arrival_error_deg"):
        expected |= {f"{name}_{j}" for j in joints}
    assert set(columns) == expected
    np.testing.assert_allclose(
        sum(columns[f"energy_J_{j}"] for j in joints), columns["energy_J"], rtol=1e-12
    )
