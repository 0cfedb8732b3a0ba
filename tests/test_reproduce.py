"""The experiment runner end to end: configs, stages, results folder, report, resume, CLI errors."""

import csv
import dataclasses
import json
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import rel_err

from baxter_jax import Evaluator, Task, box_bounds, params
from baxter_jax.cli import main
from baxter_jax.pipeline import experiment as ex
from baxter_jax.pipeline import runner as reproduce

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"
# The whole pipeline on tiny budgets (CI): one preset per stage, few evaluations.
TINY = {
    "name": "tiny",
    "task": {"n_samples": 301},
    "optimize": {
        "presets": ["strict"],
        "seeds": [0],
        "ga": {
            "population_size": 20,
            "n_subpopulations": 2,
            "max_generations": 4,
            "migration_interval": 2,
        },
        "cmaes": {"population_size": 10, "max_generations": 4},
        "multistart": {
            "n_starts": 2,
            "n_sobol": 8,
            "n_uniform": 0,
            "max_iterations": 4,
            "iterations_per_step": 2,
        },
    },
    "sensitivity": {
        "presets": ["paper"],
        "gradient_samples": 8,
        "sobol_samples": 8,
        "n_bootstrap": 5,
    },
    "stepsize": {
        "presets": ["paper"],
        "steps": [1e-6, 1e-2],
        "n_starts": 2,
        "max_iterations": 3,
        "options": {"n_sobol": 4, "n_uniform": 0},
    },
    "simulation": {"controllers": ["pd-gravity"], "dt_s": 0.004, "clearances_m": [0.0, 0.05]},
    # one solve per family (one compilation serves both), the sensitivity to the model on 4 base
    # rows, the headline results with the [optimize.cmaes] budget above and 4 Sobol' rows
    "identify": {
        "families": ["damping", "all-in-ranges"],
        "n_starts": 1,
        "n_iterations": 2,
        "sobol_n": 4,
        "headline_sobol_n": 4,
    },
}


@pytest.fixture(scope="module")
def tiny():
    return ex.from_dict(TINY)


@pytest.fixture(scope="module")
def tiny_run(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "run"
    return out, reproduce.run_experiment(tiny, out, progress=False)


@pytest.fixture(scope="module")
def mjx_301():
    return Evaluator(Task(n_samples=301), backend="mjx", dtype="float64")


# ---- configs -------------------------------------------------------------------------------------


def test_shipped_configs_load_and_reproduce_is_the_default():
    files = sorted(f for f in EXPERIMENTS.glob("*.toml") if f.stem != "learn")  # learn's own
    assert {f.stem for f in files} >= {"reproduce", "paper", "strict", "new-task-8s"}
    loaded = {f.stem: ex.load(f) for f in files}
    assert loaded["reproduce"] == ex.Experiment()
    new = loaded["new-task-8s"].task
    assert new.t_final_s != params.T_FINAL_S and new.end_deg != params.END_DEG
    for e in loaded.values():
        assert ex.from_dict(tomllib.loads(ex.to_toml(e))) == e
        assert ex.from_dict(tomllib.loads(ex.to_toml(e.quick()))) == e.quick()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"colour": "red"}, "unknown keys ['colour']"),
        ({"optimize": {"presets": ["paper", "loose"]}}, "optimize.presets: unknown ['loose']"),
        ({"optimize": {"methods": []}}, "optimize.methods: needs at least one entry"),
        ({"optimize": {"seeds": "0"}}, "optimize.seeds: expected a list"),
        ({"optimize": {"ga": {"population_size": 0}}}, "optimize.ga"),
        ({"optimize": {"cmaes": {"sigma": 0.3}}}, "optimize.cmaes"),
        ({"optimize": {"budget": 0}}, "optimize.budget: must be >= 1"),
        ({"task": {"t_final": 8.0}}, "task: unknown keys ['t_final']"),
        ({"task": {"end_deg": [0.0] * 6}}, "task.end_deg: needs 7 angles"),
        ({"task": {"start_deg": [200.0] + [0.0] * 6}}, "outside its range"),
        ({"task": {"n_samples": 1.5}}, "task.n_samples: expected an integer"),
        ({"numerics": {"backend": "pinocchio"}}, "numerics.backend"),
        ({"stepsize": {"steps": [1e-8, 2.0]}}, "stepsize.steps"),
        ({"export": {"rate_hz": -1}}, "export.rate_hz"),
        ({"name": "my run"}, "config: name"),
        ({"sensitivity": []}, "expected a table [sensitivity]"),
        ({"identify": {"families": ["friction"]}}, "identify.families: unknown ['friction']"),
        ({"identify": {"n_starts": 0}}, "identify.n_starts: must be >= 1"),
        ({"identify": {"sobol_n": 1}}, "identify.sobol_n: needs 0 (skip) or at least 2"),
        ({"identify": {"headline_presets": []}}, "identify.headline_presets: needs at least one"),
    ],
)
def test_bad_configs_are_rejected_with_the_key_named(change, message):
    with pytest.raises(ValueError, match=None) as err:
        ex.from_dict(change)
    assert message in str(err.value)


def test_load_names_the_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        ex.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ValueError, match="not valid TOML"):
        ex.load(bad)
    bad.write_text("[optimize]\npresets = ['nope']\n")
    with pytest.raises(ValueError, match=r"bad.toml: config: optimize.presets"):
        ex.load(bad)


# ---- the pipeline ----------------------------------------------------------------------------------


def test_every_stage_ran_and_the_folder_is_complete(tiny_run, tiny):
    out, results = tiny_run
    assert list(results["stages"]) == list(reproduce.STAGES)
    assert all(s["status"] == "done" for s in results["stages"].values())
    # each stage's XLA compilations counted (a fresh run's optimizers compile their programs, or
    # read them from the session's persistent cache where another test compiled them first)
    assert all(s["compilations"] >= 0 and s["compile_s"] >= 0 for s in results["stages"].values())
    optimize = results["stages"]["optimize"]
    assert optimize["compilations"] + optimize["cache_hits"] > 0
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(results))
    assert ex.load(out / "config.toml") == tiny
    prov = results["provenance"]
    assert {"versions", "device", "date_utc", "command", "source_revision"} <= set(prov)
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=False
    )
    if head.returncode == 0:  # a git checkout (CI's clean clone): the commit in use, + "dirty"
        assert prov["source_revision"].split("+")[0] == head.stdout.strip()
    for name in ("optimize/strict/ga/seed0", "sensitivity/paper/sobol", "stepsize/paper"):
        assert (out / name / "config.json").is_file() or (out / name / "results.json").is_file()
    for rel in results["plots"].values():
        assert (out / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("sensitivity/paper/sobol/sobol.png", "stepsize/paper/stepsize.png"):
        assert (out / name).is_file()


def test_references_and_optima_match_an_independent_mjx_evaluation(tiny_run, mjx_301):
    _, results = tiny_run
    for name, (B, C) in reproduce.REFERENCES.items():
        ref = mjx_301.evaluate(np.array(B), np.array(C))
        assert rel_err(results["references"][name]["energy_J"], ref.energy_J) < 1e-9
    b_lo, b_hi, c_lo, c_hi = box_bounds("strict")
    assert len(results["optimize_runs"]) == 3
    for run in results["optimize_runs"].values():
        B, C = np.array(run["B"]), np.array(run["C"])
        assert np.all((b_lo <= B) & (B <= b_hi) & (c_lo <= C) & (C <= c_hi))
        ref = mjx_301.evaluate(B, C)
        assert rel_err(run["energy_J"], ref.energy_J) < 1e-9
        feasible = bool(ref.torque_limit_ok & ref.velocity_limit_ok & ref.arrival_ok)
        assert run["feasible_strict"] == feasible
        assert rel_err(run["energy_run_dtype_J"], run["energy_J"]) < 1e-5  # float32 run
    summary = results["optimize"]["strict"]
    best = min(r["energy_J"] for r in results["optimize_runs"].values())
    assert summary["best_energy_J"] == best or not all(
        r["feasible_strict"] for r in results["optimize_runs"].values()
    )


def test_exported_trajectories_are_100_hz_si(tiny_run):
    out, results = tiny_run
    assert {
        "nominal",
        "paper-ga",
        "paper-gs",
        "strict-ga",
        "strict-cmaes",
        "strict-multistart",
    } <= set(results["trajectories"])
    with (out / results["trajectories"]["nominal"]["csv"]).open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0][0] == "t_s" and len(rows[0]) == 1 + 4 * params.N_JOINTS
    t = np.array([float(r[0]) for r in rows[1:]])
    np.testing.assert_allclose(t, np.arange(1201) / 100.0, atol=1e-12)
    q0 = np.array([float(v) for v in rows[1][1:8]])
    np.testing.assert_allclose(q0, np.deg2rad(params.START_DEG), atol=1e-12)
    coeffs = json.loads((out / results["trajectories"]["strict-ga"]["json"]).read_text())
    assert coeffs["B"] == results["optimize"]["strict"]["methods"]["ga"]["B"]


def test_report_numbers_come_from_the_results(tiny_run):
    out, results = tiny_run
    text = (out / "report.md").read_text()
    assert f"{results['references']['nominal']['energy_J']:.4f}" in text
    assert f"{params.STUDY_GS_ENERGY_J:.4f}" in text
    for method, m in results["optimize"]["strict"]["methods"].items():
        assert f"{m['energy_J']:.4f}" in text, method
    assert f"{results['optimize']['strict']['spread_percent']:.3f} %" in text
    assert results["sensitivity"]["paper/sobol"]["rankings"]["total"][0] in text
    for rel in results["plots"].values():
        assert f"({rel})" in text


def test_interrupted_run_resumes_to_the_same_numbers(tiny_run, tiny, tmp_path, monkeypatch):
    _, full = tiny_run
    out = tmp_path / "interrupted"

    def interrupt(run):
        raise KeyboardInterrupt

    # one stage after another in this process (where the patched stage is): the numbers of the
    # tiny run's stages side by side in processes of their own are those of one at a time
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "1")
    monkeypatch.setitem(reproduce.STAGE_FUNCTIONS, "sensitivity", interrupt)
    with pytest.raises(KeyboardInterrupt):
        reproduce.run_experiment(tiny, out, progress=False)
    partial = json.loads((out / "results.json").read_text())
    assert set(partial["stages"]) == {"references", "optimize"}
    monkeypatch.undo()
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "1")
    with pytest.raises(ValueError, match="already holds a run"):
        reproduce.run_experiment(tiny, out, progress=False)
    # a change to a stage already run is refused (one not yet started may change: test_faults)
    other = dataclasses.replace(tiny, optimize=dataclasses.replace(tiny.optimize, seeds=(0, 1)))
    with pytest.raises(ValueError, match=r"optimize.seeds: stored \[0\], now \[0, 1\]"):
        reproduce.run_experiment(other, out, resume=True, progress=False)
    # the identify stage has not started, so its table may change: off here (it costs a minute)
    no_identify = dataclasses.replace(tiny, identify=dataclasses.replace(tiny.identify, run=False))
    resumed = reproduce.run_experiment(no_identify, out, resume=True, progress=False)
    assert len(resumed["parts"]) == 2 and "identify" not in resumed["stages"]
    assert resumed["stages"]["optimize"] == partial["stages"]["optimize"]
    for key, run in full["optimize_runs"].items():
        assert resumed["optimize_runs"][key]["B"] == run["B"]
        assert resumed["optimize_runs"][key]["energy_J"] == run["energy_J"]
    assert (
        resumed["sensitivity"]["paper/sobol"]["values"]
        == full["sensitivity"]["paper/sobol"]["values"]
    )
    numbers = ("label", "iterations_total", "evaluations", "best_energy_J")  # not wall times
    for a, b in zip(resumed["stepsize"]["paper"]["rows"], full["stepsize"]["paper"]["rows"]):
        assert {k: a[k] for k in numbers} == {k: b[k] for k in numbers}


# ---- command line --------------------------------------------------------------------------------


def test_cli_errors(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BAXTER_JAX_CACHE", "")
    assert main(["run", str(tmp_path / "missing.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[optimize]\nmethods = ['simplex']\n")
    assert main(["run", str(bad)]) == 2
    assert "optimize.methods: unknown ['simplex']" in capsys.readouterr().err
    assert main(["reproduce", "--resume", str(tmp_path)]) == 2
    assert "holds no run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reproduce", "--budget", "5"])


def test_report_has_the_experiment_section(tiny_run):
    """report.md carries the simulated experiment's section and links its figures."""
    out, results = tiny_run
    report = (out / "report.md").read_text()
    assert "\n## The experiment in simulation" in report
    section = report[report.index("## The experiment in simulation") :]
    assert max(len(line) for line in section.splitlines()[:5]) > 20  # lines, not characters
    for path in results["experiment"]["figures"].values():
        assert f"](experiment/{path})" in report and (out / "experiment" / path).is_file()


def _energies_c_mujoco(parameters: dict, B, C, n_samples: int) -> float:
    """E of one S-curve in the model of ``parameters``, independently of the JAX code: the
    study's S-curves in numpy, C MuJoCo mj_inverse on the MJCF built with the same parameters,
    the trapezoidal rule of sum |tau qd| on the same uniform grid."""
    import mujoco

    from baxter_jax import mj_model
    from baxter_jax.physics import parametric
    from baxter_jax.physics.parametric import ModelParams

    model = mj_model(parametric.arm_params(ModelParams.from_dict(parameters)))
    data = mujoco.MjData(model)
    B, C = np.asarray(B)[None], np.asarray(C)[None]
    t = np.linspace(0.0, params.T_FINAL_S, n_samples)[:, None]
    q0 = np.deg2rad(params.START_DEG)
    A = np.deg2rad(params.END_DEG) - q0
    u, du = B * t**C, B * C * t ** (C - 1)
    ddu = B * C * (C - 1) * t ** (C - 2)
    th = np.tanh(u)
    q, qd, qdd = q0 + A * th, A * (1 - th**2) * du, A * (1 - th**2) * (ddu - 2 * th * du**2)
    power = np.empty_like(q)
    for i in range(n_samples):
        data.qpos[:], data.qvel[:], data.qacc[:] = q[i], qd[i], qdd[i]
        mujoco.mj_inverse(model, data)
        power[i] = np.abs(data.qfrc_inverse * qd[i])
    dt = params.T_FINAL_S / (n_samples - 1)
    return float(np.sum(dt * (power[1:] + power[:-1]) / 2))


def test_identify_section_matches_c_mujoco_with_the_identified_parameters(tiny_run):
    """The identify stage on a tiny budget: every family's energies (and so its residuals), the
    headline models' Table 5 energies and optima, recomputed through C MuJoCo with the
    identified parameters, and the report's table shows them."""
    from baxter_jax.studies import identify

    out, results = tiny_run
    rec = results["identify"]
    n = TINY["task"]["n_samples"]
    assert json.loads((out / "identify" / "identified.json").read_text()) == rec["identified"]
    assert [r["family"] for r in rec["identified"]] == TINY["identify"]["families"]
    text = (out / "report.md").read_text()
    assert "\n## Which model explains the study's numbers" in text
    for r in rec["identified"]:
        for name in ("nominal", "paper-ga", "paper-gs"):
            ref = _energies_c_mujoco(r["parameters"], *params.COEFFICIENT_SETS[name], n)
            assert rel_err(r["energies_J"][name], ref) < 1e-9, (r["family"], name)
            assert r["residuals"][name] == r["energies_J"][name] - identify.TARGETS_J[name]
        e = r["energies_J"]
        row = f"| {r['family']} | {e['nominal']:.4f} | {e['paper-ga']:.4f} | {e['paper-gs']:.4f} |"
        assert row in text
        assert r["plausible"] == (
            r["fits"] and r["plausibility"]["valid"] and r["plausibility"]["within_ranges"]
        )
    ours = _energies_c_mujoco(_ours_parameters(), *params.COEFFICIENT_SETS["nominal"], n)
    assert rel_err(rec["ours"]["energies_J"]["nominal"], ours) < 1e-9
    # the headline results: ours and the closest fits, each recomputed in its own model
    params_of = {r["family"]: r["parameters"] for r in rec["identified"]}
    params_of["ours"] = _ours_parameters()
    assert "ours" in rec["headline"] and len(rec["headline"]) >= 2
    for name, h in rec["headline"].items():
        p = params_of[name]
        gs = _energies_c_mujoco(p, *params.COEFFICIENT_SETS["paper-gs"], n)
        assert rel_err(h["table5"]["energy_J"]["paper-gs"], gs) < 1e-9, name
        (run,) = h["runs"]
        assert rel_err(run["best_energy_J"], _energies_c_mujoco(p, run["B"], run["C"], n)) < 1e-9
        nominal = h["table5"]["energy_J"]["nominal"]
        assert abs(run["saving_percent"] - 100 * (1 - run["best_energy_J"] / nominal)) < 1e-9
        assert f"| {name} | {nominal:.4f} |" in text
        assert len(h["sensitivity"]["ranking_total"]) == 14
    sens = rec["sensitivity"]["sobol"]
    assert sens["n_base"] == 4 and set(sens["results"]) == set(identify.RESULT_NAMES)


def _ours_parameters() -> dict:
    from baxter_jax.physics.parametric import ModelParams

    return ModelParams.default().to_dict()


def test_optimize_stage_runs_fresh_seeds_as_lanes_where_asked(tmp_path, monkeypatch):
    # lanes = true (off by default): the GA's and CMA-ES's seeds of a preset go as lanes of one
    # program (the multistart's would go one at a time), and every run still gets its own folder
    # and record
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "1")
    cfg = {
        "name": "lanes",
        "task": {"n_samples": 121},
        "optimize": {
            **TINY["optimize"],
            "presets": ["paper"],
            "methods": ["ga", "cmaes"],
            "seeds": [0, 1],
            "lanes": True,
        },
        "sensitivity": {"presets": []},
        "stepsize": {"presets": []},
        "simulation": {"run": False},
        "identify": {"run": False},
    }
    results = reproduce.run_experiment(ex.from_dict(cfg), tmp_path / "run", progress=False)
    runs = results["optimize_runs"]
    assert {k: r["lanes"] for k, r in runs.items()} == {
        f"paper/{m}/seed{s}": 2 for m in ("ga", "cmaes") for s in (0, 1)
    }
    ga = TINY["optimize"]["ga"]
    for s in (0, 1):
        assert runs[f"paper/ga/seed{s}"]["evaluations"] == ga["population_size"] * (
            ga["max_generations"] + 1
        )
        folder = tmp_path / "run" / runs[f"paper/ga/seed{s}"]["folder"]
        assert json.loads((folder / "best.json").read_text())["seed"] == s
    with pytest.raises(ValueError, match="optimize.lanes"):
        ex.from_dict({**cfg, "optimize": {**cfg["optimize"], "lanes": "sometimes"}})
