"""The cost: backends agree on whole-trajectory energies, gradients vs finite differences,
convergence in the sample count, float32 vs float64, constraint flags, batching and bad input."""

import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_coefficients, rel_err

from baxter_jax import ArmParams, Evaluator, Task, cpu_compiler_options, params

NOMINAL = tuple(np.array(v) for v in params.COEFFICIENT_SETS["nominal"])
CHUNK = 8  # one compiled chunk shape serves every batch of >= 8 candidates


@pytest.fixture(scope="module")
def batch(rng):
    """The nominal, the study's two optima and 13 random box points: (16, 7) each."""
    B, C = random_coefficients(rng, 13)
    Bs = np.vstack([params.NOMINAL_B, params.PAPER_GA_B, params.PAPER_GS_B, B])
    Cs = np.vstack([params.NOMINAL_C, params.PAPER_GA_C, params.PAPER_GS_C, C])
    return Bs, Cs


@pytest.fixture(scope="module")
def mjx64():
    return Evaluator(backend="mjx", dtype="float64", chunk_size=CHUNK)


@pytest.fixture(scope="module")
def report64(mjx64, batch):
    return mjx64.evaluate(*batch)


def test_nominal_energy_is_the_calibration_target(report64):
    assert report64.energy_J[0] == pytest.approx(params.STUDY_NOMINAL_ENERGY_J, rel=1e-10)


@pytest.mark.parametrize(("backend", "tol"), [("rnea", 1e-12), ("lagrange", 1e-9)])
def test_backends_match_mjx_energies(report64, batch, backend, tol):
    lag = Evaluator(backend=backend, dtype="float64", chunk_size=CHUNK).evaluate(*batch)
    for field in report64._fields:
        ref, got = getattr(report64, field), getattr(lag, field)
        if ref.dtype == bool:
            np.testing.assert_array_equal(got, ref, err_msg=field)
        else:
            for i in range(len(ref)):
                assert rel_err(got[i], ref[i]) <= tol, (field, i)


def test_float32_matches_float64(report64, batch, tmp_path):
    """Float32 runs of MJX and rnea (in a process without jax_enable_x64, as users run it) vs float64."""
    np.savez(tmp_path / "batch.npz", B=batch[0], C=batch[1])
    code = (
        "import sys, numpy as np\n"
        "from baxter_jax import Evaluator\n"
        "d = np.load(sys.argv[1])\n"
        "out = []\n"
        "for backend in ('mjx', 'rnea'):\n"
        f"    ev = Evaluator(backend=backend, dtype='float32', chunk_size={CHUNK})\n"
        "    r = ev.evaluate(d['B'], d['C'])\n"
        "    assert r.energy_J.dtype == np.float32, r.energy_J.dtype\n"
        "    out.append(r.energy_J)\n"
        "np.save(sys.argv[2], np.array(out))\n"
    )
    out = tmp_path / "e32.npy"
    run = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "batch.npz"), str(out)],
        check=False,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    errs = np.abs(np.load(out) - report64.energy_J) / report64.energy_J
    assert errs.max() <= 1e-5, errs.max()


def test_gradients_match_central_differences(mjx64, batch):
    B, C = (x[:CHUNK] for x in batch)
    _, gB, gC = mjx64.energy_and_grad(B, C)
    i = 3  # a random box point; FD of all 14 variables at once in one batch
    h = np.concatenate([1e-6 * B[i], 1e-6 * C[i]])
    x0 = np.concatenate([B[i], C[i]])
    steps = np.vstack([np.diag(h), -np.diag(h)])
    pts = x0 + steps
    e = mjx64.evaluate(pts[:, :7], pts[:, 7:]).energy_J
    fd = (e[:14] - e[14:]) / (2 * h)
    np.testing.assert_allclose(np.concatenate([gB[i], gC[i]]), fd, rtol=2e-6, atol=1e-7)


def test_rnea_gradients_match_mjx(mjx64, batch):
    B, C = (x[:CHUNK] for x in batch)
    ref = mjx64.energy_and_grad(B, C)
    for mode in ("reverse", "forward"):
        rnea = Evaluator(backend="rnea", dtype="float64", grad_mode=mode, grad_chunk_size=CHUNK)
        got = rnea.energy_and_grad(B, C)
        for i in range(CHUNK):
            g_ref = np.concatenate([ref[1][i], ref[2][i]])
            assert rel_err(np.concatenate([got[1][i], got[2][i]]), g_ref) <= 1e-12, (mode, i)
        np.testing.assert_allclose(got[0], ref[0], rtol=1e-12)


def test_energy_converges_with_the_sample_count():
    """Trapezoid on |tau qd|: E settles to ~1e-7 by 1201 samples (4801 as the reference)."""
    e = {
        n: float(Evaluator(Task(n_samples=n), dtype="float64").evaluate(*NOMINAL).energy_J)
        for n in (301, 1201, 4801)
    }
    assert abs(e[301] - e[4801]) / e[4801] <= 1e-5
    assert abs(e[1201] - e[4801]) / e[4801] <= 1e-6


def test_report_fields_agree_with_the_trajectory(mjx64, batch, report64):
    traj = mjx64.trajectory(*batch)
    tau, qd = traj["tau_Nm"], traj["qd_rad_s"]
    np.testing.assert_allclose(report64.peak_abs_torque_Nm, np.abs(tau).max(axis=1), rtol=1e-14)
    np.testing.assert_allclose(report64.peak_abs_velocity_rad_s, np.abs(qd).max(axis=1), rtol=1e-14)
    power = np.abs(tau * qd)
    np.testing.assert_allclose(
        report64.energy_per_joint_J, np.trapezoid(power, traj["t_s"], axis=1), rtol=1e-12
    )
    np.testing.assert_allclose(report64.energy_J, report64.energy_per_joint_J.sum(-1), rtol=1e-14)
    q_end = np.degrees(traj["q_rad"][:, -1])
    np.testing.assert_allclose(
        report64.arrival_error_deg, np.abs(q_end - params.END_DEG), atol=1e-9
    )


def test_velocity_limit_flag():
    """B = 0.025, C = 4.1 moves S0 faster than 1.5 rad/s; finite differences of q confirm it."""
    ev = Evaluator(Task(n_samples=4801), dtype="float64")
    B, C = np.full(7, 0.025), np.full(7, 4.1)
    with pytest.warns(UserWarning, match="outside the study's bounds"):
        r = ev.evaluate(B, C)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q = ev.trajectory(B, C)["q_rad"]
    fd_peak = np.abs(np.diff(q, axis=0)).max(axis=0) / (12.0 / 4800)
    np.testing.assert_allclose(r.peak_abs_velocity_rad_s, fd_peak, rtol=1e-4)
    assert fd_peak[0] > params.VELOCITY_LIMIT_RAD_S[0] and not r.velocity_limit_ok
    assert r.torque_limit_ok and r.arrival_ok


def test_torque_limit_and_arrival_flags():
    """A 5 kg payload at the hand exceeds the shoulder's 50 N m; the box corner ends short."""
    mass = list(params.LINK_MASS_KG)
    mass[6] += 5.0
    ev = Evaluator(arm=ArmParams(mass=tuple(mass)), dtype="float64")
    r = ev.evaluate(
        np.array([params.NOMINAL_B, params.B_MIN]), np.array([params.NOMINAL_C, params.C_MIN])
    )
    assert r.peak_abs_torque_Nm[0, 1] > 50 and not r.torque_limit_ok[0]
    assert r.arrival_ok[0] and not r.arrival_ok[1]


def test_pure_functions_under_jit_vmap_grad(mjx64, batch, report64):
    B, C = (x[:CHUNK].reshape(2, 4, 7) for x in batch)
    opts = cpu_compiler_options()  # what a CPU user passes to their own jit (README)
    energies = jax.jit(jax.vmap(jax.vmap(mjx64.energy)), compiler_options=opts)(B, C)
    np.testing.assert_allclose(np.asarray(energies).ravel(), report64.energy_J[:CHUNK], rtol=1e-12)
    # the gradient through the default backend (MJX's reverse pass compiles for minutes on a
    # CPU), held to MJX's own batched gradient
    rnea = Evaluator(backend="rnea", dtype="float64", chunk_size=CHUNK)
    grad = jax.jit(jax.grad(lambda b, c: jnp.sum(rnea.energy(b, c)), argnums=(0, 1)))
    gB_all, gC_all = grad(B, C)
    _, gB, gC = mjx64.energy_and_grad(B.reshape(-1, 7), C.reshape(-1, 7))
    np.testing.assert_allclose(np.asarray(gB_all).reshape(-1, 7), gB, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(gC_all).reshape(-1, 7), gC, rtol=1e-10)


def test_chunking_and_batch_shapes(mjx64, batch, report64):
    B, C = batch
    r = mjx64.evaluate(B[:13].reshape(13, 1, 7), C[:13].reshape(13, 1, 7))  # 13 = 8 + padded 5
    assert r.energy_J.shape == (13, 1) and r.peak_abs_torque_Nm.shape == (13, 1, 7)
    np.testing.assert_array_equal(r.energy_J[:, 0], report64.energy_J[:13])
    single = mjx64.evaluate(B[0], C[0])
    assert single.energy_J.shape == () and single.energy_per_joint_J.shape == (7,)


def test_positive_work_measure(mjx64, batch):
    pos = Evaluator(dtype="float64", energy_measure="positive", chunk_size=CHUNK)
    traj = mjx64.trajectory(*(x[:CHUNK] for x in batch))
    power = np.maximum(traj["tau_Nm"] * traj["qd_rad_s"], 0)
    ref = np.trapezoid(power, traj["t_s"], axis=1).sum(-1)
    np.testing.assert_allclose(pos.evaluate(*(x[:CHUNK] for x in batch)).energy_J, ref, rtol=1e-12)


@pytest.mark.parametrize(
    ("B", "C", "match"),
    [
        (np.ones(6), np.ones(6) * 3, r"shape \(..., 7\)"),
        (np.array([np.nan] + [0.01] * 6), np.full(7, 3.0), "NaN or inf"),
        (np.full(7, 0.01), np.array([np.inf] + [3.0] * 6), "NaN or inf"),
        (np.array([0.0] + [0.01] * 6), np.full(7, 3.0), "B must be > 0"),
        (np.full(7, 0.01), np.full(7, 1.5), "C must be >= 2"),
        (np.full((2, 7), 0.01), np.full((3, 7), 3.0), "same shape"),
    ],
)
def test_bad_coefficients(mjx64, B, C, match):
    with pytest.raises(ValueError, match=match):
        mjx64.evaluate(B, C)


def test_out_of_bounds_is_allowed_but_flagged(mjx64):
    B = np.array(params.NOMINAL_B)
    B[0] = 0.05
    with pytest.warns(UserWarning, match="outside the study's bounds.*B of s0"):
        r = mjx64.evaluate(B, np.array(params.NOMINAL_C))
    assert np.isfinite(r.energy_J)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"backend": "pinocchio"}, "unknown backend"),
        ({"dtype": "float16"}, "unknown dtype"),
        ({"precision": "tf32"}, "unknown precision"),
        ({"energy_measure": "net"}, "unknown energy measure"),
        ({"chunk_size": 0}, "chunk_size"),
    ],
)
def test_bad_evaluator_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Evaluator(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"start_deg": (0.0,) * 6}, "7 finite angles"),
        ({"end_deg": (100.0,) + params.END_DEG[1:]}, "s0 at 100.0 deg is outside"),
        ({"t_final_s": -1.0}, "t_final_s"),
        ({"n_samples": 1}, "n_samples"),
    ],
)
def test_bad_task(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Task(**kwargs)


def test_float64_without_x64_is_a_clear_error():
    code = "from baxter_jax import Evaluator\nEvaluator(dtype='float64')"
    out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True)
    assert out.returncode != 0 and "jax_enable_x64" in out.stderr
