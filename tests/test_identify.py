"""Model parameters as a traced input (physics/parametric.py) and the identification (studies/identify.py)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import rel_err

from baxter_jax import COEFFICIENT_SETS, Evaluator, Task, energy_report, mj_model, params
from baxter_jax.cli.app import build_parser
from baxter_jax.physics import parametric
from baxter_jax.physics.parametric import ModelParams
from baxter_jax.studies import identify

N_T = 121  # a short grid: every check here compares two computations on the same grid
TASK = Task(n_samples=N_T)


@pytest.fixture(scope="module")
def torque():
    return parametric.torque_with_params()


def _random_model(rng) -> ModelParams:
    return ModelParams(
        jnp.asarray(rng.uniform(0.8, 1.2, 7)),
        jnp.asarray(rng.uniform(-0.02, 0.02, (7, 3))),
        jnp.asarray(rng.uniform(0.0, 0.5, 7)),
        jnp.asarray(rng.uniform(0.0, 2.0, 7)),
        jnp.asarray(rng.uniform(0.0, 4000.0)),
    )


def _energy_fn(torque, B, C):
    def energy(x):
        model = ModelParams.from_flat(x)
        fun = lambda q, qd, qdd: torque(q, qd, qdd, model)
        return energy_report(B, C, TASK, torque=fun, n_samples=N_T).energy_J

    return energy


def test_default_params_give_todays_energies(torque):
    B, C = (jnp.asarray(np.array(v)) for v in zip(*COEFFICIENT_SETS.values()))
    base = ModelParams.default()
    fun = lambda q, qd, qdd: torque(q, qd, qdd, base)
    e = jax.jit(lambda b, c: energy_report(b, c, TASK, torque=fun, n_samples=N_T).energy_J)(B, C)
    ev = Evaluator(TASK, dtype="float64")
    ref = jax.jit(ev.energy)(B, C)
    assert rel_err(e, ref) <= 1e-12


def test_study_results_match_the_evaluator_of_the_same_arm(rng, torque):
    """The report's energies, dE/dB at the nominal and projected gradient at Table 5 GS against
    the constant-folded Evaluator of the same model (``arm_params``; its own reverse mode), at a
    random model."""
    B, C = identify._coefficients(jnp.float64)
    model = _random_model(rng)
    out = jax.jit(lambda m: identify.study_results(m, torque, N_T))(model)
    ev = Evaluator(TASK, parametric.arm_params(model), dtype="float64")
    e, dE_dB, dE_dC = ev.energy_and_grad(np.asarray(B), np.asarray(C))
    assert rel_err(out["energy_J"], e) <= 1e-11
    assert rel_err(out["dE_dB_nominal"], dE_dB[0]) <= 1e-10
    at_lo, at_hi = identify._active_bounds()
    g = np.r_[dE_dB[2] / params.B_SCALE, dE_dC[2] / params.C_SCALE]
    pg = np.where(at_lo, np.minimum(g, 0.0), np.where(at_hi, np.maximum(g, 0.0), g))
    assert np.all((np.asarray(out["projected_gradient"]) == 0.0) == (pg == 0.0))
    assert rel_err(out["projected_gradient"], pg) <= 1e-10


def test_torques_match_c_mujoco_with_the_same_parameters(rng, torque):
    f = jax.jit(torque)
    for _ in range(2):
        model = _random_model(rng)
        m = mj_model(parametric.arm_params(model))
        d = mujoco.MjData(m)
        q = rng.uniform(-np.pi, np.pi, (16, 7))
        qd = rng.uniform(-3, 3, (16, 7))
        qdd = rng.uniform(-10, 10, (16, 7))
        tau = np.asarray(f(q, qd, qdd, model))
        for i in range(16):
            d.qpos[:], d.qvel[:], d.qacc[:] = q[i], qd[i], qdd[i]
            mujoco.mj_inverse(m, d)
            assert rel_err(tau[i], d.qfrc_inverse) <= 1e-10


def test_parameter_gradients_match_central_differences(rng, torque):
    B, C = (jnp.asarray(v) for v in COEFFICIENT_SETS["paper-gs"])
    energy = jax.jit(_energy_fn(torque, B, C))
    x0 = jnp.asarray(np.asarray(_random_model(rng).flat))
    grad = np.asarray(jax.jit(jax.grad(_energy_fn(torque, B, C)))(x0))
    names = identify.parameter_names()
    # one entry of every field, on joints that move in this trajectory
    for name in ("mass_scale_s1", "com_offset_m_e0_y", "armature_kg_m2_s0"):
        i = names.index(name)
        h = 1e-5 * max(1.0, abs(float(x0[i])))
        e = np.zeros(x0.size)
        e[i] = h
        fd = (float(energy(x0 + e)) - float(energy(x0 - e))) / (2 * h)
        assert abs(grad[i] - fd) <= 1e-6 * max(1.0, abs(fd)), (name, grad[i], fd)
    for name in ("damping_N_m_s_rad_w0", "spring_stiffness_N_m"):
        i = names.index(name)
        h = 1e-4 * max(1.0, abs(float(x0[i])))
        e = np.zeros(x0.size)
        e[i] = h
        fd = (float(energy(x0 + e)) - float(energy(x0 - e))) / (2 * h)
        assert abs(grad[i] - fd) <= 1e-6 * max(abs(fd), 1e-3), (name, grad[i], fd)


def test_least_squares_jacobian_equals_forward_mode_and_central_differences(rng, torque):
    """The identification's Jacobian (energy rows by reverse mode) times a direction equals the
    forward-mode derivative along it (jax.jvp, what jax.jacfwd computed per column before) and
    central differences."""
    from baxter_jax.params import ArmParams

    arm = ArmParams()
    base = ModelParams.default(arm, jnp.float64)
    lo, hi = parametric.com_extent_boxes(arm)
    box = tuple(jnp.asarray(v, jnp.float64) for v in (lo, hi, np.asarray(arm.com)))
    target = jnp.asarray([29.771, 23.7338, 23.7268])
    scales = jnp.asarray(rng.uniform(0.5, 2.0, 43))
    residuals, jacobian = identify._least_squares(
        torque, base, box, target, scales, identify.Weights(), N_T, 1.0
    )
    mask = jnp.ones(43, bool)
    bounded = jnp.zeros(43, bool)
    box_np = tuple(np.asarray(b) for b in box)
    z = jnp.asarray(
        identify._model_to_unconstrained(_random_model(rng), box_np, np.zeros(43, bool))
    )
    jac = np.asarray(jax.jit(jacobian)(z, mask, bounded))
    assert jac.shape == (46, 43)
    r = lambda z: residuals(z, mask, bounded)
    along = jax.jit(lambda z, v: jax.jvp(r, (z,), (v,))[1])
    for _ in range(2):
        v = jnp.asarray(rng.standard_normal(43))
        assert rel_err(jac @ np.asarray(v), along(z, v)) < 1e-10
    r = jax.jit(r)
    for i in rng.choice(43, 2, replace=False):
        h = 1e-6 * max(1.0, abs(float(z[i])))
        fd = (np.asarray(r(z.at[i].add(h))) - np.asarray(r(z.at[i].add(-h)))) / (2 * h)
        assert rel_err(jac[:, i], fd) < 1e-5, i


def test_arm_params_round_trip_and_plausibility():
    base = ModelParams.default()
    check = identify.plausibility(base)
    assert check["valid"] and check["within_ranges"]
    assert float(identify.distance(base)) == 0.0
    heavy = ModelParams(base.mass_scale.at[0].set(-1.0), *list(vars(base).values())[1:])
    assert not identify.plausibility(heavy)["checks"]["masses_positive"]
    far = ModelParams(
        base.mass_scale, base.com_offset_m.at[2, 0].set(1.0), *list(vars(base).values())[2:]
    )
    assert not identify.plausibility(far)["checks"]["com_inside_link"]
    damped = ModelParams(
        *list(vars(base).values())[:3], base.damping_N_m_s_rad + 3.0, base.spring_stiffness_N_m
    )
    assert identify.plausibility(damped)["valid"]
    assert not identify.plausibility(damped)["within_ranges"]
    assert np.isclose(float(identify.distance(damped)), np.sqrt(7) * 1.5)


def test_valid_means_mujoco_builds_the_model_and_only_valid_fits_are_re_run():
    """A fit with 8 starts of 60 iterations drove a link's mass scale to 5e-171 (exp of a z far
    below 0): positive, but MuJoCo refuses it. Validity is what MuJoCo accepts, and the headline
    models pass such a fit over for the closest valid one."""
    base = ModelParams.default()

    def scaled(k):
        return ModelParams(base.mass_scale.at[0].set(k), *list(vars(base).values())[1:])

    for k, builds in ((4.6e-171, False), (1e-16, False), (1e-9, True), (1.0, True)):
        valid = identify.plausibility(scaled(k))["valid"]
        try:
            mj_model(parametric.arm_params(scaled(k)))
            built = True
        except ValueError as err:
            assert "mjMINVAL" in str(err)
            built = False
        assert valid == built == builds, k

    def record(family, model, residual):
        check = identify.plausibility(model)
        return {
            "family": family,
            "parameters": model.to_dict(),
            "residuals": {"nominal": residual},
            "plausibility": check,
            "plausible": False,
        }

    far = ModelParams(*list(vars(base).values())[:3], base.damping_N_m_s_rad + 3.0, 0.0)
    recs = [record("all", scaled(4.6e-171), 1e-3), record("damping", far, 1e-2)]
    assert list(identify.headline_models(recs)) == ["ours", "damping"]
    assert list(identify.headline_models(recs[:1])) == ["ours"]


def test_synthetic_identification_recovers_known_parameters(torque):
    """Energies computed with known parameters, recovered from them (two unknowns, three energies:
    GA and GS move together under every parameter, so the third direction is ill-conditioned)."""
    names = identify.parameter_names()
    free = ("damping_N_m_s_rad_s0", "spring_stiffness_N_m")
    mask = np.isin(np.array(names), free)
    truth = np.asarray(ModelParams.default().flat).copy()
    truth[names.index("damping_N_m_s_rad_s0")] = 1.2
    truth[names.index("spring_stiffness_N_m")] = 2000.0
    model = ModelParams.from_flat(jnp.asarray(truth))
    e = jax.jit(lambda m: identify.study_results(m, torque, N_T)["energy_J"])(model)
    targets = dict(zip(identify.SETS, map(float, e)))
    (found,) = identify.identify(
        {"synthetic": mask},
        targets_J=targets,
        n_samples=N_T,
        n_starts=2,
        n_iterations=25,
        weights=identify.Weights(energy_tol=1e-6, distance=1e-12),
    )
    x = np.asarray(found.model.flat)
    for name in free:
        i = names.index(name)
        assert abs(x[i] - truth[i]) <= 1e-4 * abs(truth[i]), (name, x[i], truth[i])
    assert max(abs(r) for r in found.residuals.values()) <= 1e-6
    record = found.to_dict()
    assert set(record["parameters"]) == {n for n, _ in parametric.FIELDS}
    assert set(record["energies_J"]) == {"nominal", "paper-ga", "paper-gs"}
    ours = identify.ours_summary(N_T)
    lines = identify.identification_section([record], ours)
    assert lines[0] == "## Which model explains the study's numbers"
    assert any(line.startswith("| synthetic |") for line in lines)


def test_cli_parser_has_identify():
    args = build_parser().parse_args(["identify", "--out", "x", "--families", "damping"])
    assert args.families == "damping" and callable(args.handler)


def test_run_identification_writes_its_folder(tmp_path):
    """The `identify` run end to end on a tiny budget: identified.json has every field of every
    family, the section and the plot are written, and the folder is never reused."""
    import json

    out = tmp_path / "id"
    run = identify.run_identification(
        str(out), ("damping",), n_samples=N_T, n_starts=1, n_iterations=2, sobol_n=0
    )
    records = json.loads((out / "identified.json").read_text())
    assert [r["family"] for r in records] == ["damping"] and run["identified"] == records
    (rec,) = records
    assert {"family", "parameters", "energies_J", "residuals", "distance", "plausible"} <= set(rec)
    p = rec["parameters"]
    assert len(p["mass_scale"]) == 7 and np.shape(p["com_offset_m"]) == (7, 3)
    assert set(rec["energies_J"]) == {"nominal", "paper-ga", "paper-gs"}
    assert all(np.isfinite(v) for v in rec["energies_J"].values())
    assert (out / "section.md").read_text().startswith("#")
    assert (out / "energy-shares.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="already holds"):
        identify.run_identification(str(out), ("damping",), n_samples=N_T, sobol_n=0)
