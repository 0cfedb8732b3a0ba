"""The experiment runner and `baxter-jax optimize` on the energy problem, with small budgets.

Runs use a 121-sample time grid and the fast backend (no exactness is claimed here: the problem's
values are checked against the evaluator in test_problem.py); runs with the same settings share
one cached problem, so their jitted steps compile once.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import io
import itertools
import json
import subprocess
import sys

import numpy as np
import pytest

from baxter_jax import cli, params
from baxter_jax.physics.dynamics import BACKENDS
from baxter_jax.studies.common import evaluator_for
from baxter_jax.studies.optimization import optimize
from baxter_jax.util.progress import ProgressBar

FAST = "rnea" if "rnea" in BACKENDS else "mjx"
SAMPLES = 121
SMALL = {  # method: (options, budget)
    "ga": ({"population_size": 32, "n_subpopulations": 4, "migration_interval": 4}, 32 * 13),
    "cmaes": ({"population_size": 16}, 16 * 12),
    "multistart": (
        {
            "n_starts": 4,
            "n_sobol": 16,
            "n_uniform": 16,
            "max_iterations": 8,
            "iterations_per_step": 2,
        },
        None,
    ),
}
REPORT_FIELDS = (
    "energy_J",
    "energy_per_joint_J",
    "peak_abs_torque_Nm",
    "peak_abs_velocity_rad_s",
    "arrival_error_deg",
    "torque_limit_ok",
    "velocity_limit_ok",
    "arrival_ok",
    "within_paper_bounds",
    "bounds_violations",
    "settings",
)


@pytest.fixture(scope="module")
def ev():
    return evaluator_for(backend=FAST, n_samples=SAMPLES)  # float64: the test session's x64


def _run(method, ev, preset="paper", seed=0, **kwargs):
    options, budget = SMALL[method]
    kwargs.setdefault("budget", budget)
    return optimize(method, preset, seed, options=options, evaluator=ev, progress=False, **kwargs)


@pytest.fixture(scope="module")
def paper_runs(ev, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {m: (_run(m, ev, out_dir=root / m, checkpoint_every=3), root / m) for m in SMALL}


@pytest.mark.parametrize("method", list(SMALL))
def test_each_method_improves_on_nominal_within_bounds(paper_runs, method):
    best, folder = paper_runs[method]
    nominal = best["references_J"]["nominal"]
    assert nominal == pytest.approx(params.STUDY_NOMINAL_ENERGY_J, rel=1e-3)  # 121 samples
    assert best["best_energy_J"] < nominal and best["beats"]["nominal"]
    assert best["saving_vs_nominal_percent"] > 0
    B, C = np.array(best["B"]), np.array(best["C"])
    assert np.all(B >= params.B_MIN) and np.all(B <= params.B_MAX)
    assert np.all(C >= params.C_MIN) and np.all(C <= params.C_MAX)
    report = best["report"]
    assert set(REPORT_FIELDS) <= set(report) and report["energy_J"] == best["best_energy_J"]
    assert best["objective_J"] == pytest.approx(
        best["best_energy_J"], rel=1e-9
    )  # paper: no penalty
    assert best["feasible_strict"] == (
        report["torque_limit_ok"] and report["velocity_limit_ok"] and report["arrival_ok"]
    )
    options, budget = SMALL[method]
    if budget is not None:
        assert best["evaluations"] <= budget and best["stop"] == "budget"
    assert best["complete"]
    # the folder: config, history, best point (and minima)
    config = json.loads((folder / "config.json").read_text())
    assert config["run"]["method"] == method and config["run"]["seed"] == 0
    assert config["run"]["model"]["n_samples"] == SAMPLES and "versions" in config["parts"][0]
    with open(folder / "history.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == best["steps"] > 0
    bests = [float(r["best_energy_J"]) for r in rows]
    assert all(b1 <= b0 for b0, b1 in itertools.pairwise(bests))  # best so far never rises
    assert bests[-1] == pytest.approx(best["objective_J"], rel=1e-12)
    assert int(rows[-1]["evaluations"]) == best["evaluations"]
    assert json.loads((folder / "best.json").read_text())["B"] == best["B"]
    if method == "multistart":
        minima = json.loads((folder / "minima.json").read_text())
        assert 1 <= len(minima) <= options["n_starts"]
        assert minima[0]["objective_J"] == pytest.approx(best["objective_J"])
        assert [m["objective_J"] for m in minima] == sorted(m["objective_J"] for m in minima)
        assert best["gradient_evaluations"] > 0


def test_ga_budget_sets_generations_and_cmaes_never_exceeds_it(paper_runs):
    ga_best, _ = paper_runs["ga"]
    assert ga_best["total_steps"] == 12 and ga_best["evaluations"] == 32 * 13
    cma_best, _ = paper_runs["cmaes"]
    assert cma_best["total_steps"] == 12 and cma_best["evaluations"] == 16 * 12


def test_strict_best_is_feasible(ev):
    best = _run("ga", ev, preset="strict")
    assert best["feasible_strict"], best["report"]
    assert best["objective_J"] == pytest.approx(best["best_energy_J"], rel=1e-9)  # no penalty left
    assert best["best_energy_J"] < best["references_J"]["nominal"]


def test_seed_determinism(ev, paper_runs):
    again = _run("ga", ev)
    first, _ = paper_runs["ga"]
    assert again["B"] == first["B"] and again["C"] == first["C"]
    assert again["best_energy_J"] == first["best_energy_J"]
    other = _run("ga", ev, seed=1)
    assert other["B"] != first["B"]


def test_resume_equals_uninterrupted_run(ev, paper_runs, tmp_path):
    full, _ = paper_runs["ga"]
    part = _run("ga", ev, out_dir=tmp_path / "ga", max_steps=5, checkpoint_every=2)
    assert part["steps"] == 5 and not part["complete"] and part["stop"] == "max_steps"
    resumed = _run("ga", ev, resume_dir=tmp_path / "ga", checkpoint_every=2)
    assert resumed["complete"] and resumed["steps"] == full["steps"]
    for key in ("B", "C", "best_energy_J", "objective_J", "evaluations"):
        assert resumed[key] == full[key], key
    with open(tmp_path / "ga" / "history.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == list(range(1, full["steps"] + 1))
    config = json.loads((tmp_path / "ga" / "config.json").read_text())
    assert len(config["parts"]) == 2
    # resuming a finished run changes nothing (the budget was reached: no extra step)
    again = _run("ga", ev, resume_dir=tmp_path / "ga")
    assert again["B"] == full["B"] and again["evaluations"] == full["evaluations"]


@pytest.fixture
def strict_relaxed(ev, monkeypatch):
    """The runner's strict problem with the energy alone (same box) as its relaxation."""
    from baxter_jax.problem import Formulation, make_problem

    runner = importlib.import_module(
        "baxter_jax.studies.optimization"
    )  # the module, not the function
    formulation = Formulation("strict")
    problem = make_problem(formulation, ev)
    if problem.relaxation is None:
        problem = dataclasses.replace(problem, relaxation=make_problem("paper", ev))
    monkeypatch.setitem(runner._PROBLEMS, (id(ev), formulation, None), (ev, problem))
    return problem


@pytest.mark.parametrize("method", ["cmaes", "multistart"])
def test_resume_across_the_relaxation_restart(ev, strict_relaxed, tmp_path, method):
    full = _run(method, ev, preset="strict", out_dir=tmp_path / "full", checkpoint_every=1)
    with open(tmp_path / "full" / "history.csv") as fh:
        best = [float(r["best_energy_J"]) for r in csv.DictReader(fh)]
    relaxed_steps = sum(b == np.inf for b in best)  # the strict objective is unknown until then
    assert 0 < relaxed_steps < len(best) and np.all(np.isfinite(best[relaxed_steps:]))
    part = _run(method, ev, preset="strict", out_dir=tmp_path / "part", max_steps=relaxed_steps)
    assert not part["complete"] and part["objective_J"] == np.inf
    resumed = _run(method, ev, preset="strict", resume_dir=tmp_path / "part")
    assert resumed["complete"] and resumed["steps"] == full["steps"]
    for key in ("B", "C", "best_energy_J", "objective_J", "evaluations", "gradient_evaluations"):
        assert resumed[key] == full[key], key


def _main(capsys, *args):
    code = cli.main(["optimize", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_resume_multistart_from_the_folder_alone(capsys, tmp_path, paper_runs):
    full, _ = paper_runs["multistart"]
    options, _ = SMALL["multistart"]
    flags = [f"{k}={v}" for k, v in options.items()]
    common = ["--backend", FAST, "--samples", str(SAMPLES), "--x64", "--json"]
    opts = [a for f in flags for a in ("--option", f)]
    out_dir = str(tmp_path / "ms")
    code, out, err = _main(
        capsys, "--method", "multistart", "--max-steps", "2", "--out", out_dir, *common, *opts
    )
    assert code == 0, err
    assert not json.loads(out)["complete"]
    code, out, err = _main(capsys, "--resume", out_dir, "--x64", "--json")
    assert code == 0, err
    record = json.loads(out)
    assert record["complete"] and record["B"] == full["B"] and record["C"] == full["C"]
    assert record["evaluations"] == full["evaluations"]
    assert "best" in err  # the progress bar went to stderr


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"method": "pso"}, "unknown method 'pso'"),
        ({"preset": "tight"}, "unknown preset 'tight'"),
        ({"budget": -5}, r"budget \(evaluations\) must be an integer >= 1, got -5"),
        ({"budget": 40}, "budget 40 is too small for the GA"),
        ({"seed": -1}, "seed must be an integer"),
        ({"options": {"populaton_size": 10}}, "unknown baxter_jax.optim.ga.Config option"),
        ({"options": {"population_size": 30}}, "must be divisible by n_subpopulations"),
    ],
)
def test_bad_configs_are_rejected(ev, kwargs, message):
    args = {"method": "ga", "preset": "paper", "seed": 0, "options": SMALL["ga"][0], **kwargs}
    with pytest.raises(ValueError, match=message):
        optimize(evaluator=ev, progress=False, **args)


def test_bad_resume_and_out_folders_are_rejected(ev, tmp_path, paper_runs):
    _, folder = paper_runs["ga"]
    with pytest.raises(ValueError, match="holds no run"):
        _run("ga", ev, resume_dir=tmp_path / "missing")
    with pytest.raises(ValueError, match=r"different run \(seed: stored 0, now 3"):
        _run("ga", ev, seed=3, resume_dir=folder)
    with pytest.raises(ValueError, match="already holds a run; continue it with --resume"):
        _run("ga", ev, out_dir=folder)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--method", "pso"], "invalid choice: 'pso'"),
        (["--method", "ga", "--preset", "tight"], "invalid choice: 'tight'"),
        (["--method", "ga", "--budget", "-1"], "budget (evaluations) must be an integer >= 1"),
        (["--resume", "/nonexistent/run"], "holds no run"),
        (["--preset", "paper"], "--method is required"),
        (["--method", "ga", "--option", "nonsense"], "expected KEY=VALUE"),
    ],
)
def test_cli_bad_input_exits_2(capsys, args, message):
    try:
        code = cli.main(["optimize", *args])
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_cli_json_prints_one_object(tmp_path):
    options, _ = SMALL["ga"]
    opts = [a for k, v in options.items() for a in ("--option", f"{k}={v}")]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "baxter_jax.cli",
            "optimize",
            "--method",
            "ga",
            "--preset",
            "paper-t5",
            "--seed",
            "2",
            "--budget",
            "96",
            "--device",
            "cpu",
            "--backend",
            FAST,
            "--samples",
            str(SAMPLES),
            "--out",
            str(tmp_path / "run"),
            "--json",
            *opts,
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    record = json.loads(proc.stdout)  # the whole of stdout is one JSON object
    for key in ("best_energy_J", "evaluations", "wall_s", "feasible_strict", "report", "versions"):
        assert key in record
    assert len(record["B"]) == len(record["C"]) == 7 and record["evaluations"] == 96
    assert record["report"]["settings"]["dtype"] == "float32"
    assert record["report"]["energy_J"] == record["best_energy_J"]
    assert np.all(np.array(record["B"]) >= 0.009) and np.all(np.array(record["C"]) <= 4.1)
    assert "best" in proc.stderr and (tmp_path / "run" / "best.json").is_file()


def test_progress_bar_lines():
    stream = io.StringIO()
    bar = ProgressBar("ga/paper/seed 0", 4, stream=stream, width=4, interval_s=0.0)
    for step in range(1, 5):
        bar.update(step, f"best {30.0 - step:.6f} J  evals {10 * step}")
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 4 and lines[-1].startswith("ga/paper/seed 0 4/4 [####] best 26.000000 J")
    assert "evals 40" in lines[-1]
    held = io.StringIO()  # not a terminal: at most one line per interval, the last one on close
    bar = ProgressBar("cmaes", 10, stream=held, interval_s=1e9)
    for step in range(1, 4):
        bar.update(step, f"best {1.0 / step:.6f} J  evals {step}")
    bar.close()
    lines = held.getvalue().splitlines()
    assert (
        len(lines) == 2 and lines[0].startswith("cmaes 1/10") and lines[1].startswith("cmaes 3/10")
    )


# Runs of every optimizer on a float32 problem with a relaxation (an analytic objective whose
# constants take the points' dtype), and the GA through optimize() on the float32 energy: the
# same code in this process (jax_enable_x64 on) and in a subprocess (off).
FLOAT32_RUNS = f"""
import jax, jax.numpy as jnp, numpy as np
from baxter_jax.optim import BoxProblem, cmaes, ga, multistart, run
from baxter_jax.studies.common import evaluator_for
from baxter_jax.studies.optimization import optimize

def sphere(centre):
    return lambda x: jnp.sum((x - jnp.asarray(centre, x.dtype)) ** 2, axis=-1)

lower, upper, scale = np.zeros(4), np.array([1.0, 2.0, 3.0, 4.0]), np.array([1e2, 1.0, 1.0, 1e-1])
box = dict(scale=scale, dtype="float32")
relaxed = BoxProblem(lower, upper, sphere([0.3, 0.1, 2.9, 1.7]), **box)
problem = BoxProblem(lower, upper, sphere([0.7, 0.4, 2.1, 3.3]), relaxation=relaxed, **box)
configs = {{
    "ga": (ga, ga.Config(population_size=16, n_subpopulations=2, migration_interval=2), 6),
    "cmaes": (cmaes, cmaes.Config(population_size=8, max_generations=10, relaxed_fraction=0.5), 10),
    "multistart": (
        multistart,
        multistart.Config(n_starts=2, n_sobol=8, n_uniform=8, max_iterations=12,
                          relaxed_fraction=0.5, iterations_per_step=2),
        6,
    ),
}}
out = {{}}
for name, (module, config, steps) in configs.items():
    res = run(module, jax.random.PRNGKey(3), problem, config, max_steps=steps, block_steps=4)
    out[name] = [res.result.x.tolist(), float(res.result.fun), int(res.result.n_fev),
                 np.asarray(res.history["best_f"]).tolist()]
ev = evaluator_for(backend={FAST!r}, dtype="float32", n_samples={SAMPLES})
options, budget = {SMALL["ga"]!r}
r = optimize("ga", "strict", 3, budget, options=options, evaluator=ev, progress=False)
out["ga-energy"] = [r["best_energy_J"], r["B"], r["C"], r["evaluations"]]
"""


def test_float32_runs_do_not_depend_on_x64():
    """A float32 run gives the same numbers, bit for bit, with jax_enable_x64 on (this session, as
    in `reproduce`) and off (a subprocess, as in `baxter-jax optimize`): the optimizers' state,
    draws and hyperparameters take the problem's dtype (every optimizer, across the relaxation
    restart), and so does the study's path through optimize() on the energy."""
    code = FLOAT32_RUNS + "import json; print(json.dumps(out))\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    without_x64 = json.loads(proc.stdout.strip().splitlines()[-1])
    scope: dict = {}
    exec(FLOAT32_RUNS, scope)  # noqa: S102 (the subprocess's code, run here with x64 on)
    with_x64 = json.loads(json.dumps(scope["out"]))
    assert set(with_x64) == {"ga", "cmaes", "multistart", "ga-energy"}
    for name in ("cmaes", "multistart"):  # the relaxation ran first, then the problem itself
        best = with_x64[name][3]
        assert best[0] == float("inf") and np.isfinite(best[-1]), (name, best)
    for name in with_x64:
        assert with_x64[name] == without_x64[name], name


def test_a_custom_move_and_box_with_a_reference(tmp_path):
    """Another move (8 s) and a box of one's own: no saving without a reference; with one, the
    saving against its independently evaluated energy; the best point inside the box; the best
    trajectory written at 100 Hz."""
    start = np.array(params.START_DEG) + 5.0
    end = np.array(params.END_DEG) - 5.0
    ev = evaluator_for(backend=FAST, n_samples=SAMPLES, start_deg=start, end_deg=end, t_final_s=8.0)
    lower = np.r_[np.full(7, 0.02), np.full(7, 2.4)]
    upper = np.r_[np.full(7, 0.06), np.full(7, 3.6)]
    plain = _run("ga", ev, box=(lower, upper))
    assert plain["references_J"] == {} and plain["saving_percent"] is None
    x = np.r_[plain["B"], plain["C"]]
    assert np.all(x >= lower) and np.all(x <= upper)
    ref_B, ref_C = np.full(7, 0.04), np.full(7, 3.0)
    best = _run("ga", ev, box=(lower, upper), reference=(ref_B, ref_C), out_dir=tmp_path / "run")
    e_ref = float(ev.evaluate(ref_B, ref_C).energy_J)
    assert best["references_J"] == {"reference": pytest.approx(e_ref, rel=1e-12)}
    assert best["saving_percent"] == pytest.approx(100 * (1 - best["best_energy_J"] / e_ref))
    rows = (tmp_path / "run" / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 8 * 100 + 1 and rows[0].startswith("t_s,q_S0_rad")
    with pytest.raises(ValueError, match="box: B_s0 must stay > 0"):
        _run("ga", ev, box=(np.r_[np.zeros(7), np.full(7, 2.4)], upper))


@pytest.mark.parametrize("method", ["ga", "cmaes"])
def test_seeds_as_lanes_write_the_folders_of_runs_alone(ev, tmp_path, method):
    from baxter_jax.studies.optimization import optimize_lanes

    options, budget = SMALL[method]
    dirs = [tmp_path / f"seed{s}" for s in (0, 1)]
    lanes = optimize_lanes(
        method, "paper", [0, 1], budget, options=options, evaluator=ev, out_dirs=dirs
    )
    for seed, lane, folder in zip((0, 1), lanes, dirs, strict=True):
        alone = _run(method, ev, seed=seed, out_dir=tmp_path / f"alone{seed}")
        # the same run up to the batched program's last bits: same budget, same quality
        assert lane["seed"] == seed and lane["complete"] and lane["stop"] == alone["stop"]
        assert lane["evaluations"] == alone["evaluations"] and lane["steps"] == alone["steps"]
        assert abs(lane["best_energy_J"] - alone["best_energy_J"]) < 0.01 * alone["best_energy_J"]
        assert {p.name for p in folder.iterdir()} == {
            p.name for p in (tmp_path / f"alone{seed}").iterdir()
        }
        stored = json.loads((folder / "best.json").read_text())
        assert stored["B"] == lane["B"] and stored["seed"] == seed
        config = json.loads((folder / "config.json").read_text())
        assert config["run"]["seed"] == seed
        # a lane's folder is a run's folder: resuming the finished run changes nothing
        again = _run(method, ev, seed=seed, resume_dir=folder)
        assert again["B"] == lane["B"] and again["evaluations"] == lane["evaluations"]
    with pytest.raises(ValueError, match="distinct seeds"):
        optimize_lanes(method, "paper", [1, 1], budget, options=options, evaluator=ev)
    with pytest.raises(ValueError, match="already holds a run"):
        optimize_lanes(
            method, "paper", [0, 1], budget, options=options, evaluator=ev, out_dirs=dirs
        )
