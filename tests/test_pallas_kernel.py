"""The fused Pallas kernel ('rnea-pallas') computes the XLA path's report and gradients (float64).

On the CPU the kernel runs in Pallas' interpreter, so these tests check the kernel's own
arithmetic (the time loop, Kahan sums, NaN-safe peaks, the adjoint at the peak samples, the
folding of vmap into candidates) against the independent XLA route (``rnea``, itself held to MJX
at 1e-12 in test_dynamics.py). The Triton lowering, which only a GPU runs, is checked by lowering
the same functions for CUDA (no GPU needed). Float32 on the GPU: benchmarks/kernel.py.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_coefficients, rel_err

from baxter_jax import Evaluator, Task, box_bounds
from baxter_jax.energy import Move
from baxter_jax.physics import pallas_kernel, rnea
from baxter_jax.physics.model import mj_model

TASK = Task(n_samples=21)  # few samples: the interpreter's cost is compilation, not the loop
# The cost of these tests is XLA:CPU compiling the interpreted kernels; LLVM's optimizations are
# not needed to check their arithmetic (about a third less compile time).
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@pytest.fixture(scope="module")
def evaluators():
    return (
        Evaluator(TASK, backend="rnea-pallas", dtype="float64"),
        Evaluator(TASK, backend="rnea", dtype="float64"),
    )


def _with_corners(rng, n: int):
    """n random candidates of the box, then its all-low and all-high corners and two mixed ones."""
    B, C = random_coefficients(rng, n, "paper")
    b_lo, b_hi, c_lo, c_hi = (np.asarray(v) for v in box_bounds("paper"))
    mixed = rng.integers(0, 2, (2, 7)).astype(bool)
    corner_B = np.stack([b_lo, b_hi, *np.where(mixed, b_hi, b_lo)])
    corner_C = np.stack([c_lo, c_hi, *np.where(mixed, c_lo, c_hi)])
    return np.concatenate([B, corner_B]), np.concatenate([C, corner_C])


def test_report_equals_the_xla_path_and_carries_nan(rng, evaluators):
    kernel, xla = evaluators
    B, C = _with_corners(rng, 4)
    B[1, 3] = np.nan  # the pure function reports NaN for it; the others stay exact
    a = jax.jit(kernel.report, compiler_options=FAST_COMPILE)(jnp.asarray(B), jnp.asarray(C))
    b = jax.jit(xla.report)(jnp.asarray(B), jnp.asarray(C))
    ok = np.arange(len(B)) != 1
    for field in a._fields:
        x, ref = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        assert x.shape == ref.shape, field
        assert rel_err(x[ok], ref[ok]) < 1e-10, field
    assert np.isnan(np.asarray(a.energy_J)[1])
    assert np.isnan(np.asarray(a.peak_abs_torque_Nm)[1]).all()  # every joint feels the NaN
    assert not np.asarray(a.feasible)[1]


@pytest.mark.slow  # about 60 s of CPU: XLA compiles the interpreted adjoint and the XLA gradient
def test_gradient_equals_the_xla_path(rng, evaluators):
    """The strict objective's value and gradient in B, C and a traced move (start, end, t_f),
    written as the optimizers write it: a vmap over single candidates."""
    kernel, xla = evaluators
    B, C = _with_corners(rng, 2)  # the corners violate the torque or velocity limits
    n = len(B)
    base = Move.of(TASK)
    move = Move(
        base.start_deg + jnp.asarray(rng.uniform(-2, 2, (n, 7))),
        base.end_deg + jnp.asarray(rng.uniform(-2, 2, (n, 7))),
        jnp.asarray(rng.uniform(10.0, 14.0, n)),
    )

    def loss(ev):
        one = lambda b, c, m: ev.objective(b, c, m, gradient=True)
        return lambda b, c, m: jnp.sum(jax.vmap(one)(b, c, m) ** 2)

    args = (jnp.asarray(B), jnp.asarray(C), move)
    fit = lambda fn: jax.jit(
        jax.value_and_grad(fn, argnums=(0, 1, 2)), compiler_options=FAST_COMPILE
    )
    value, got = fit(loss(kernel))(*args)
    value_ref, ref = fit(loss(xla))(*args)
    assert rel_err(value, value_ref) < 1e-10
    objective, energy = jax.jit(lambda *a: (xla.objective(*a), xla.energy(*a)))(*args)
    penalized = np.asarray(objective) > np.asarray(energy) + 1e-9
    assert penalized.any() and (~penalized).any()  # both kinds of candidate are checked
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
        for row in range(n):  # each candidate on its own scale
            assert rel_err(x[row], y[row]) < 1e-10


@pytest.mark.parametrize("gradient", [False, True])
def test_kernels_lower_to_triton(gradient):
    """The GPU lowering (Triton) accepts every primitive of both kernels; no GPU is needed."""
    cfg = pallas_kernel.KernelConfig(rnea.chain_from_model(mj_model()), 21, interpret=False)
    move = Move.of(TASK, jnp.float32)
    B = jnp.full((200, 7), 0.015, jnp.float32)
    C = jnp.full((200, 7), 3.0, jnp.float32)

    def report(b, c, m):
        return pallas_kernel.time_integrals(cfg, b, c, m.start_deg, m.end_deg, m.t_final_s)

    def loss(b, c, m):  # energy, peaks and the move: the adjoint with every term
        e, peak_tau, peak_qd = report(b, c, m)
        return e.sum() + jnp.sum(peak_tau**2) + peak_qd.sum()

    fn = jax.grad(loss, argnums=(0, 1, 2)) if gradient else report
    text = jax.jit(fn).trace(B, C, move).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("triton") >= 1


def test_bad_settings_are_rejected():
    chain = rnea.chain_from_model(mj_model())
    with pytest.raises(ValueError, match="block must be a positive power of 2"):
        pallas_kernel.KernelConfig(chain, 21, block=100)
    with pytest.raises(ValueError, match="energy measure"):
        pallas_kernel.KernelConfig(chain, 21, energy_measure="all")
    with pytest.raises(ValueError, match="reverse mode only"):
        Evaluator(TASK, backend="rnea-pallas", grad_mode="forward")
