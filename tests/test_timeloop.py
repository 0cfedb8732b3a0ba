"""The time loop of the fast path (`time_block`) computes the vectorized report, in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_coefficients, rel_err

from baxter_jax import Evaluator, Task
from baxter_jax.physics.timeloop import blocks


def test_blocks_weights_are_the_trapezoid_rule():
    t = np.linspace(0.0, 12.0, 1201)
    tb, wb = blocks(t, 64)
    assert tb.shape == wb.shape == (19, 64)
    np.testing.assert_allclose(wb.sum(), 12.0, rtol=1e-14)  # integrates 1 exactly
    np.testing.assert_allclose(np.sum(wb * tb), 72.0, rtol=1e-14)  # and t exactly: t_f^2 / 2
    assert np.all(wb.ravel()[1201:] == 0) and np.all(tb.ravel()[1201:] == 12.0)
    with pytest.raises(ValueError, match="time block"):
        blocks(t, 0)


@pytest.mark.parametrize(
    ("backend", "block", "measure"),
    [("rnea", 64, "abs"), ("rnea", 7, "positive")],
)
def test_looped_report_equals_the_vectorized_one(rng, backend, block, measure):
    task = Task(n_samples=301)
    ref = Evaluator(task, backend=backend, dtype="float64", energy_measure=measure)
    looped = Evaluator(
        task, backend=backend, dtype="float64", energy_measure=measure, time_block=block
    )
    assert ref.time_block == 301 and looped.time_block == block
    B, C = random_coefficients(rng, 6, "paper")
    a, b = ref.evaluate(B, C), looped.evaluate(B, C)
    for field in a._fields:
        assert rel_err(getattr(b, field), getattr(a, field)) < 1e-12, field


def test_looped_report_any_batch_shape_jit_vmap_and_grad(rng):
    task = Task(n_samples=201)
    ref = Evaluator(task, dtype="float64")
    looped = Evaluator(task, dtype="float64", time_block=16)
    B, C = (jnp.asarray(x.reshape(2, 3, 7)) for x in random_coefficients(rng, 6, "paper"))
    e = jax.jit(looped.energy)(B, C)
    assert e.shape == (2, 3)
    assert rel_err(e, ref.energy(B, C)) < 1e-12
    assert rel_err(jax.vmap(looped.energy)(B, C), e) < 1e-12
    g = jax.grad(lambda b, c: looped.energy(b, c).sum(), argnums=(0, 1))(B, C)
    g_ref = jax.grad(lambda b, c: ref.energy(b, c).sum(), argnums=(0, 1))(B, C)
    for x, y in zip(g, g_ref):
        assert rel_err(x, y) < 1e-12
    f = jax.jacfwd(lambda c: looped.energy(B[0, 0], c))(C[0, 0])
    assert rel_err(f, g_ref[1][0, 0]) < 1e-12


def test_bad_time_block_is_rejected():
    with pytest.raises(ValueError, match="time_block must be a positive integer"):
        Evaluator(time_block=0)


def test_grad_time_block_gives_the_same_gradients(rng):
    """energy_and_grad and the problem's value_and_grad differentiate the report blocked by
    grad_time_block; looped or vectorized, they agree with the vectorized pass at 1e-12."""
    from baxter_jax import make_problem

    task = Task(n_samples=201)
    ref = Evaluator(task, dtype="float64")
    looped = Evaluator(task, dtype="float64", time_block=301, grad_time_block=16)
    assert (looped.time_block, looped.grad_time_block) == (201, 16)
    assert ref.grad_time_block == 201  # default: the vectorized pass
    B, C = random_coefficients(rng, 5, "paper")
    for a, b in zip(looped.energy_and_grad(B, C), ref.energy_and_grad(B, C)):
        assert rel_err(a, b) < 1e-12
    x = np.concatenate([B, C], axis=1)
    for preset in ("paper", "strict"):
        got = make_problem(preset, looped).value_and_grad(x)
        want = make_problem(preset, ref).value_and_grad(x)
        for a, b in zip(got, want):
            assert rel_err(a, b) < 1e-12, preset
    with pytest.raises(ValueError, match="grad_time_block must be a positive integer"):
        Evaluator(grad_time_block=0)
