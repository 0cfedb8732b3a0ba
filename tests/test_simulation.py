"""The simulated experiment: scene, control laws, closed-loop rollouts, MJX vs C, renders, CLI.

References are independent of the code under test: C MuJoCo (mj_step, mj_geomDistance, the
compiled arm model), the model's inverse-dynamics energy (Evaluator), analytic control laws.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless renders (sim_figures defaults to EGL anyway)

import contextlib
import dataclasses
import io
import json
import pathlib

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import rel_err

from baxter_jax import cli, params
from baxter_jax.cli.common import EXIT_USAGE
from baxter_jax.energy import Evaluator, Task
from baxter_jax.physics import closed_loop, control, model, scene
from baxter_jax.studies import simulation
from baxter_jax.util.io import mark_non_finite, write_json_atomic


@pytest.fixture(scope="module")
def scene_mj():
    return scene.scene_model()


def _model_energy(B, C, n_samples: int) -> float:
    ev = Evaluator(Task(n_samples=n_samples), backend="rnea", dtype="float64")
    return float(ev.evaluate(np.asarray(B)[None], np.asarray(C)[None]).energy_J[0])


# ---- scene --------------------------------------------------------------------------------------


def test_scene_asset_equals_generator():
    assert pathlib.Path(scene.ASSET_PATH).read_text() == scene.scene_xml()


def test_scene_motors_contacts_and_inertia(scene_mj):
    m = scene_mj
    assert m.nu == params.N_JOINTS
    for j, limit in enumerate(params.TORQUE_LIMIT_NM):
        assert m.actuator_trntype[j] == mujoco.mjtTrn.mjTRN_JOINT
        assert m.actuator(j).trnid[0] == m.joint(params.JOINT_NAMES[j]).id
        np.testing.assert_array_equal(m.actuator_ctrlrange[j], (-limit, limit))
        np.testing.assert_array_equal(m.actuator_forcerange[j], (-limit, limit))
    assert not m.jnt_limited.any()
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)  # pairs only
    pairs = {
        frozenset((m.geom(int(a)).name, m.geom(int(b)).name))
        for a, b in zip(m.pair_geom1, m.pair_geom2)
    }
    assert pairs == {
        frozenset(p) for p in (("hand", "object"), ("object", "stand"), ("object", "floor"))
    }
    arm = model.mj_model()
    n = arm.nbody
    np.testing.assert_array_equal(m.body_mass[:n], arm.body_mass)  # the massless hand adds nothing
    np.testing.assert_array_equal(m.body_inertia[:n], arm.body_inertia)
    assert m.body_mass[n] == pytest.approx(params.OBJECT_MASS_KG)


def test_placement_gap_at_goal_is_the_clearance():
    for clearance in (0.0, 0.03):
        m = scene.scene_model(clearance_m=clearance)
        d = mujoco.MjData(m)
        d.qpos[: params.N_JOINTS] = np.radians(params.END_DEG)
        mujoco.mj_kinematics(m, d)
        fromto = np.zeros(6)
        gap = mujoco.mj_geomDistance(m, d, m.geom("hand").id, m.geom("object").id, 1.0, fromto)
        assert gap == pytest.approx(clearance, abs=2e-6)  # the place is rounded to 1 um


# ---- control laws -------------------------------------------------------------------------------


def test_control_laws_numpy_and_jax_agree_with_the_formula(rng):
    q, qd, qr, qdr, g = (rng.normal(size=7) for _ in range(5))
    kp, kd = np.asarray(params.PD_KP_NM_RAD), np.asarray(params.PD_KD_NM_S_RAD)
    limit = np.asarray(params.TORQUE_LIMIT_NM)
    expected = {"pd": kp * (qr - q) + kd * (qdr - qd)}
    expected["pd-gravity"] = expected["pd-feedforward"] = expected["pd"] + g
    for mode in control.CONTROLLERS:
        tau, sat = control.control_torque(mode, q, qd, qr, qdr, kp, kd, g, limit)
        np.testing.assert_allclose(tau, np.clip(expected[mode], -limit, limit), rtol=1e-14)
        np.testing.assert_array_equal(sat, np.abs(expected[mode]) > limit)
        tau_j, sat_j = control.control_torque(
            mode, *(jnp.asarray(x) for x in (q, qd, qr, qdr, kp, kd, g, limit))
        )
        np.testing.assert_allclose(np.asarray(tau_j), tau, rtol=1e-14)
        np.testing.assert_array_equal(np.asarray(sat_j), sat)


def test_reference_hold_is_piecewise_constant():
    B, C = params.COEFFICIENT_SETS["nominal"]
    _, q, _, _ = control.step_references(B, C, params.START_DEG, params.END_DEG, 1.0, 1e-3, 100.0)
    np.testing.assert_array_equal(q[10:20], np.repeat(q[10:11], 10, axis=0))
    assert not np.array_equal(q[19], q[20])
    with pytest.raises(ValueError, match="whole steps"):
        control.hold_steps(1e-3, 300.0)


# ---- closed loop --------------------------------------------------------------------------------


def test_feedforward_tracks_and_its_energy_is_the_models():
    """pd-feedforward: <= 1e-3 deg tracking, energy within 0.01 % of the model's, shrinking with dt."""
    B, C = params.COEFFICIENT_SETS["nominal"]
    mj = scene.scene_model(with_object=False)
    diffs = {}
    for dt in (4e-3, 2e-3, 1e-3):
        mj.opt.timestep = dt
        r = control.rollout_c(mj, B, C, controller="pd-feedforward")
        measured_J = np.sum(np.abs(r.tau_Nm * r.qd_rad_s[:-1])) * dt
        model_J = _model_energy(B, C, round(params.T_FINAL_S / dt) + 1)
        diffs[dt] = abs(measured_J / model_J - 1.0)
        if dt == 1e-3:
            assert np.degrees(np.abs(r.q_rad - r.q_ref_rad)).max() <= 1e-3
            assert diffs[dt] <= 1e-4
    assert diffs[4e-3] > diffs[2e-3] > diffs[1e-3]


def test_torque_saturation_is_respected():
    """A move far faster than the arm allows saturates, and the applied torque never exceeds the limit."""
    mj = scene.scene_model(with_object=False)
    B, C = np.full(7, 3.0), np.full(7, 3.0)
    r = control.rollout_c(mj, B, C, controller="pd-gravity", t_final_s=1.0)
    limit = np.asarray(params.TORQUE_LIMIT_NM)
    assert r.saturated.any()
    assert np.all(np.abs(r.tau_Nm) <= limit)
    # MuJoCo applies exactly what was sent: replay the torques open loop and compare the actuator forces
    d = mujoco.MjData(mj)
    d.qpos[: params.N_JOINTS] = r.q_ref_rad[0]
    for k in range(200):
        d.ctrl[:] = r.tau_Nm[k]
        mujoco.mj_step(mj, d)
        np.testing.assert_array_equal(d.actuator_force, r.tau_Nm[k])
    np.testing.assert_array_equal(d.qpos[: params.N_JOINTS], r.q_rad[200])


def _planted_reference(mj, distance_m: float, t_final_s: float):
    """From rest at the goal pose, drive the hand `distance_m` along the approach axis (J+ step)."""
    d = mujoco.MjData(mj)
    q_end = np.radians(params.END_DEG)
    d.qpos[: params.N_JOINTS] = q_end
    mujoco.mj_kinematics(mj, d)
    mujoco.mj_comPos(mj, d)
    site = mj.site(model.END_EFFECTOR_SITE).id
    jac = np.zeros((3, mj.nv))
    mujoco.mj_jacSite(mj, d, jac, None, site)
    axis = d.site_xmat[site].reshape(3, 3)[:, 2]
    dq = np.linalg.pinv(jac[:, : params.N_JOINTS]) @ (distance_m * axis)
    n = control.n_steps(t_final_s, mj.opt.timestep)
    s = np.clip(np.arange(n + 1) * mj.opt.timestep / (0.6 * t_final_s), 0.0, 1.0)
    shape = 3 * s**2 - 2 * s**3  # smooth 0 -> 1
    q = q_end + shape[:, None] * dq
    return q, np.zeros_like(q), np.zeros_like(q)


@pytest.mark.parametrize("distance_m, hits", [(0.1, True), (-0.05, False)])
def test_object_displaced_only_when_the_hand_is_driven_through_it(scene_mj, distance_m, hits):
    tf = 1.5
    ref = _planted_reference(scene_mj, distance_m, tf)
    B, C = params.COEFFICIENT_SETS["nominal"]
    r = control.rollout_c(
        scene_mj,
        B,
        C,
        controller="pd-gravity",
        start_deg=params.END_DEG,
        t_final_s=tf,
        reference_override=ref,
    )
    col = closed_loop.measurements(r)["collision"]
    h = params.OBJECT_HALF_SIZE_M
    if hits:
        assert col["first_contact_s"] is not None and col["peak_contact_force_N"] > 0
        assert col["min_hand_clearance_m"] < 0
        assert col["object_displacement_m"] > 0.1 * h
    else:
        assert col["first_contact_s"] is None and col["peak_contact_force_N"] == 0
        assert col["min_hand_clearance_m"] >= params.OBJECT_CLEARANCE_M - 2e-6  # at the start
        assert col["object_displacement_m"] < 0.01 * h  # only settling on the stand


def test_mjx_rollout_float64_equals_c_mujoco():
    """Contact-free scene, pd-gravity: MJX (rnea holding torque) vs C (mj_inverse), q over the run."""
    tf = 0.5
    B = np.stack([np.full(7, 1.5), np.full(7, 2.5)])
    C = np.stack([np.full(7, 3.0), np.full(7, 2.5)])
    roll = simulation.mjx_rollout(jnp.float64, t_final_s=tf, chunk_size=2, record_q=True)
    out = roll(B, C)
    mj = scene.scene_model(with_object=False)
    for i in range(2):
        r = control.rollout_c(mj, B[i], C[i], controller="pd-gravity", t_final_s=tf)
        assert rel_err(out["q_rad"][i], r.q_rad) <= 1e-8
        energy = np.sum(np.abs(r.tau_Nm * r.qd_rad_s[:-1]), axis=0) * r.dt
        assert rel_err(out["energy_per_joint_J"][i], energy) <= 1e-8
        np.testing.assert_array_equal(out["saturated_steps"][i], r.saturated.sum(axis=0))


# ---- renders, stage, CLI ------------------------------------------------------------------------


def test_render_is_not_blank_and_poses_differ(scene_mj):
    from baxter_jax.pipeline import sim_figures

    a = sim_figures.render_pose(scene_mj, np.radians(params.START_DEG), width=160, height=120)
    b = sim_figures.render_pose(scene_mj, np.radians(params.END_DEG), width=160, height=120)
    assert a.shape == (120, 160, 3) and a.dtype == np.uint8
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 20 and a.std() > 5
    assert np.mean(np.any(a != b, axis=-1)) > 0.01  # over 1 % of the pixels change


def test_experiment_stage_record_and_report(tmp_path):
    rec = simulation.experiment_stage(
        tmp_path, {}, controllers=("pd-gravity",), dt=4e-3, clearances_m=(0.02,), with_fit=False
    )
    assert set(rec["runs"]) == set(simulation.STUDY_SETS)
    on_disk = json.loads((tmp_path / "experiment.json").read_text())
    assert on_disk["savings"]["paper-gs"]["pd-gravity"]["theory_saving_J"] == pytest.approx(
        _model_energy(*params.COEFFICIENT_SETS["nominal"], params.N_SAMPLES)
        - _model_energy(*params.COEFFICIENT_SETS["paper-gs"], params.N_SAMPLES),
        rel=1e-9,
    )
    text = simulation.report_section(rec)
    assert "Eq. 23" in text and "clearance 2 cm" in text and "disagree" in text


def _cli(argv):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(argv)
    return rc, buf.getvalue()


def test_cli_json_fields_and_refusal(tmp_path):
    rc, text = _cli(["simulate", "--coeffs", "nominal", "--dt", "0.004", "--json"])
    assert rc == 0
    out = json.loads(text)
    for key in ("measured_energy_J", "model_energy_J", "saturated_steps"):
        assert isinstance(out[key], (int, float))
    assert len(out["max_tracking_error_deg"]) == 7 and len(out["final_error_deg"]) == 7
    assert set(out["collision"]) >= {
        "first_contact_s",
        "peak_contact_force_N",
        "object_displacement_m",
    }
    assert out["model_energy_J"] == pytest.approx(
        _model_energy(*params.COEFFICIENT_SETS["nominal"], params.N_SAMPLES), rel=1e-12
    )
    exported = {"label": "gs", "B": list(params.PAPER_GS_B), "C": list(params.PAPER_GS_C)}
    exported["task"] = {"start_deg": list(params.START_DEG), "end_deg": list(params.END_DEG)}
    exported["task"]["t_final_s"] = 12.0
    (tmp_path / "gs.json").write_text(json.dumps(exported))
    rc, text = _cli(
        ["simulate", "--trajectory", str(tmp_path / "gs.json"), "--dt", "0.004", "--json"]
    )
    assert rc == 0
    out = json.loads(text)
    assert out["label"] == "gs" and out["B"] == list(params.PAPER_GS_B)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "result.json").write_text("{}")
    rc, _ = _cli(["simulate", "--dt", "0.004", "--out", str(tmp_path / "taken")])
    assert rc == EXIT_USAGE
    assert (tmp_path / "taken" / "result.json").read_text() == "{}"


def test_write_json_is_strict(tmp_path):
    record = mark_non_finite({"x": float("nan"), "y": [1.0, float("inf")]})
    path = write_json_atomic(tmp_path / "r.json", record)
    assert json.loads(path.read_text()) == {
        "x": None,
        "y": [1.0, None],
        "non_finite_replaced": True,
    }


def test_cli_render_writes_the_figures(tmp_path):
    from PIL import Image

    out = tmp_path / "run"
    rc, _ = _cli(["simulate", "--dt", "0.004", "--render", "--out", str(out)])
    assert rc == 0
    record = json.loads((out / "result.json").read_text())
    assert set(record["files"]) == {"torques", "power", "snapshots"}
    with Image.open(out / record["files"]["snapshots"]) as png:
        assert np.asarray(png).std() > 5


def test_gif_covers_the_run(tmp_path):
    from PIL import Image

    from baxter_jax.pipeline import sim_figures

    mj = scene.scene_model()
    B, C = np.full(7, 1.5), np.full(7, 3.0)
    solid = control.rollout_c(mj, B, C, t_final_s=1.0)
    shadow = control.rollout_c(mj, *params.COEFFICIENT_SETS["nominal"], t_final_s=1.0)
    path = sim_figures.write_gif(mj, solid, shadow, tmp_path / "m.gif", width=160, height=120)
    with Image.open(path) as gif:
        durations = []
        for k in range(gif.n_frames):
            gif.seek(k)
            durations.append(gif.info["duration"])
    assert gif.n_frames > 5  # identical frames may be merged, their durations added
    assert sum(durations) == pytest.approx(1e3 * (1.0 + sim_figures.GIF_FRAME_S), abs=1)


@pytest.mark.parametrize("method", ["ga", "cmaes"])
def test_optimize_tracked_minimizes_the_measured_energy(method):
    """GA and CMA-ES driven through ask/tell by batched MJX rollouts (a short move): the best
    point's float32 MJX objective equals its measured energy in the float64 C loop (1e-3:
    float32 against float64 over the run)."""
    task = Task(t_final_s=1.0, n_samples=101)
    options = (
        {"population_size": 8, "n_subpopulations": 1, "max_generations": 2}
        if method == "ga"
        else {"population_size": 6, "max_generations": 2}
    )
    best = simulation.optimize_tracked(
        method, "paper", seed=0, options=options, task=task, dt=0.004, chunk_size=8
    )
    assert best["evaluations"] == (24 if method == "ga" else 12)
    assert best["measured_energy_J"] == pytest.approx(best["objective_J"], rel=1e-3)
    assert np.all(np.isfinite(best["B"])) and best["model_energy_J"] > 0


def test_cli_optimize_objective_tracked(tmp_path, capsys):
    """`optimize --objective tracked` through the CLI: one JSON object, best.json in a new folder."""
    out = tmp_path / "tracked"
    args = ["optimize", "--method", "cmaes", "--preset", "paper", "--objective", "tracked"]
    args += ["--tf", "1", "--samples", "101", "--option", "population_size=6"]
    args += ["--option", "max_generations=1", "--out", str(out), "--json"]
    assert cli.main(args) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["evaluations"] == 6 and record["controller"] == "pd-gravity"
    assert json.loads((out / "best.json").read_text())["B"] == record["B"]
    assert cli.main([*args[:-3], "--resume", str(out)]) == EXIT_USAGE


def test_closed_loops_in_worker_processes_equal_the_same_loops_here(monkeypatch):
    """simulate_many in two spawned processes against one at a time in this process: the same
    records and rollouts, bit for bit (C MuJoCo's arithmetic does not depend on the process)."""
    monkeypatch.setattr(simulation, "PARALLEL_MIN_STEPS", 0)
    nominal, gs = params.COEFFICIENT_SETS["nominal"], params.COEFFICIENT_SETS["paper-gs"]
    jobs = [
        {"B": nominal[0], "C": nominal[1], "dt": 0.004},
        {"B": gs[0], "C": gs[1], "dt": 0.004, "controller": "pd", "clearance_m": 0.0},
        {"B": gs[0], "C": gs[1], "dt": 0.004, "controller": "pd-feedforward"},
    ]
    keep = [True, False, True]
    apart = simulation.simulate_many(jobs, keep, workers=2)
    here = simulation.simulate_many(jobs, keep, workers=1)
    for (res_a, r_a), (res_h, r_h), k in zip(apart, here, keep, strict=True):
        assert json.dumps(res_a) == json.dumps(res_h)
        assert (r_a is None) == (r_h is None) == (not k)
        if k:
            for field in dataclasses.fields(r_a):
                a, h = getattr(r_a, field.name), getattr(r_h, field.name)
                np.testing.assert_array_equal(a, h, err_msg=field.name)
    with pytest.raises(TypeError, match=r"unknown simulation keywords \['clearance'\]"):
        simulation.simulate_many([{"B": nominal[0], "C": nominal[1], "clearance": 0.1}])
    # The model's energies are computed once per set and grid (here two sets on two grids), and
    # are those of model_energy_J on each grid.
    calls = []
    real = simulation.model_energy_J
    monkeypatch.setattr(
        simulation, "model_energy_J", lambda *a: calls.append(a[2].n_samples) or real(*a)
    )
    again = simulation.simulate_many(jobs, keep, workers=1)
    assert sorted(calls) == sorted([1201, 1201, 3001, 3001])
    for (res, _), job in zip(again, jobs, strict=True):
        assert res["model_energy_J"] == real(job["B"], job["C"], Task())
        assert res["model_energy_step_grid_J"] == real(job["B"], job["C"], Task(n_samples=3001))


def test_closed_loop_workers_import_no_jax():
    """A closed-loop worker (spawned: it imports its parent's main module, e.g. the baxter-jax
    script, and physics/closed_loop.py) needs numpy, SciPy and C MuJoCo, not JAX."""
    import subprocess
    import sys

    code = (
        "import sys, baxter_jax, baxter_jax.cli, baxter_jax.physics.closed_loop; "
        "print(sorted(m for m in sys.modules if m == 'jax' or m.startswith('jax.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
