"""Fault injection and adversarial use (issue 13): kills at the write points of results folders,
corrupt files, folders that are not ours, NaN results, under-resolved grids, and the smaller cases.

Kills are deterministic: the atomic writer is patched to die (``os._exit`` in a subprocess, an
exception in process) at its k-th call, before or after the rename, never by timing.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from baxter_jax import Evaluator, Task, params
from baxter_jax.cli import main
from baxter_jax.optim import BoxProblem, base, cmaes, ga, save_state
from baxter_jax.pipeline import experiment as ex
from baxter_jax.pipeline import runner
from baxter_jax.studies.common import evaluate_record, evaluator_for, feasible
from baxter_jax.studies.optimization import optimize
from baxter_jax.util import io as uio

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _fault_worker import RUN

NOMINAL = tuple(np.array(v) for v in params.COEFFICIENT_SETS["nominal"])


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _strict(text: str):
    """json.loads that refuses NaN / Infinity tokens."""
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != uio.LOCK_NAME
    }


# ---- 1. overwrites: every command claims its --out before any work --------------------------


def _experiment_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    uio.write_json_atomic(path / "results.json", {"config": {}, "stages": {}})
    return path


def test_sensitivity_refuses_a_run_folder(capsys, tmp_path):
    folder = _experiment_folder(tmp_path / "run")
    before = _files(folder)
    args = ["sensitivity", "--function", "ishigami", "--method", "sobol", "--samples", "8"]
    code, out, err = _cli(capsys, *args, "--json", "--out", str(folder))
    assert code == 2 and str(folder) in err and "already holds files" in err and out == ""
    assert _files(folder) == before


def test_stepsize_refuses_an_optimize_folder(capsys, tmp_path):
    folder = tmp_path / "opt"
    folder.mkdir()
    uio.write_json_atomic(folder / "config.json", {"run": {"method": "ga"}})
    before = _files(folder)
    code, _, err = _cli(capsys, "stepsize", "--steps", "1e-6", "--out", str(folder))
    assert code == 2 and f"--out {folder} already holds files (config.json)" in err
    assert _files(folder) == before


def test_optimize_refuses_a_folder_of_other_files(capsys, tmp_path):
    folder = tmp_path / "other"
    folder.mkdir()
    (folder / "best.json").write_text("{}")
    (folder / "history.csv").write_text("mine\n")
    before = _files(folder)
    code, _, err = _cli(capsys, "optimize", "--method", "ga", "--out", str(folder))
    assert code == 2 and "already holds files (best.json, history.csv)" in err
    assert _files(folder) == before


def test_run_refuses_a_folder_with_a_hand_written_config(capsys, tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "config.toml").write_text("# my notes\n")
    toml = tmp_path / "e.toml"
    toml.write_text(ex.to_toml(_tiny_experiment()))
    code, _, err = _cli(capsys, "run", str(toml), "--out", str(folder), "--quiet")
    assert code == 2 and "already holds files (config.toml)" in err
    assert (folder / "config.toml").read_text() == "# my notes\n"


# ---- 2 and 7. late checks and crashes become messages before any work -------------------------


@pytest.mark.parametrize("command", ["stepsize", "sensitivity", "optimize"])
def test_unwritable_or_file_out_is_refused_at_once(capsys, tmp_path, command):
    extra = {
        "stepsize": ["--steps", "1e-6"],
        "sensitivity": ["--function", "ishigami", "--method", "sobol", "--samples", "8"],
        "optimize": ["--method", "ga"],
    }[command]
    code, out, err = _cli(capsys, command, *extra, "--json", "--out", "/proc/x")
    assert code == 2 and "--out /proc/x cannot be written" in err and out == ""
    a_file = tmp_path / "f"
    a_file.write_text("x")
    code, _, err = _cli(capsys, command, *extra, "--out", str(a_file))
    assert code == 2 and f"--out {a_file} is a file, not a folder" in err


def test_stepsize_options_typo_is_found_when_the_config_loads():
    with pytest.raises(ValueError, match="stepsize.options"):
        ex.from_dict({"stepsize": {"options": {"n_sobl": 4}}})


def test_a_folder_in_use_is_refused(tmp_path):
    folder = tmp_path / "busy"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import sys; from baxter_jax.util.io import claim_results_dir; "
                f"c = claim_results_dir({str(folder)!r}); print('ready', flush=True); "
                "sys.stdin.read()"
            ),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(HERE.parent)},
    )
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(ValueError, match=rf"{folder} is in use by another process \(pid"):
            uio.claim_results_dir(folder)
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    uio.claim_results_dir(folder).release()  # free again once the holder has gone


def test_optimize_refuses_an_unresolved_grid_before_creating_the_folder(capsys, tmp_path):
    for option in (("--samples", "3"), ("--tf", "1e9"), ("--tf", "1e30")):
        out = tmp_path / "o"
        code, _, err = _cli(capsys, "optimize", "--method", "ga", *option, "--out", str(out))
        assert code == 2 and "the time grid does not resolve the move" in err, option
        assert not out.exists()


def test_samples_beyond_memory_are_refused_before_work(capsys):
    code, _, err = _cli(capsys, "evaluate", "--samples", "100000000")
    assert code == 2 and "GB of device memory" in err


@pytest.mark.parametrize(
    "backend, gradient, measured_GB",
    [("rnea", True, 8.8), ("rnea", False, 2.1), ("mjx", True, 10.47), ("mjx", False, 9.4)],
)
def test_the_studys_settings_fit_an_h100(monkeypatch, backend, gradient, measured_GB):
    """The memory estimate at a GPU's default chunks against the peaks measured on one H100
    (energy.default_chunk_size's docstring): at least the measured peak, and within the 63.8 GB
    that XLA gives itself on an H100 (the estimate once refused reproduce there: 83.6 GB)."""
    from baxter_jax.studies import common

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    need = common.estimated_memory_bytes(backend, params.N_SAMPLES, gradient) / 1e9
    assert measured_GB <= need <= 63.8, need
    if gradient or backend != "rnea":  # rnea's energy loop keeps 64 samples live at any length
        assert common.estimated_memory_bytes(backend, 10**8, gradient) / 1e9 > 80


def test_sigint_during_optimize_prints_the_resume_command(capsys, tmp_path, monkeypatch):
    from baxter_jax.studies import optimization  # the command imports optimize when it runs

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optimization, "optimize", interrupted)
    out = tmp_path / "o"
    code, _, err = _cli(capsys, "optimize", "--method", "ga", "--out", str(out))
    assert code == 130 and f"baxter-jax optimize --resume {out}" in err
    assert "Traceback" not in err


def test_empty_batch_gives_an_empty_report():
    ev = evaluator_for(backend="rnea", n_samples=61)
    report = ev.evaluate(np.zeros((0, 7)), np.zeros((0, 7)))
    assert report.energy_J.shape == (0,) and report.peak_abs_torque_Nm.shape == (0, 7)


# ---- 3. checkpoints and folders survive a kill at every write point -------------------------


def _worker(out: Path, k: int, mode: str, cache: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(HERE / "_fault_worker.py"), str(out), str(k), mode],
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(HERE.parent), "FAULT_JAX_CACHE": str(cache)},
    )


def _tiny_run(ev, **kwargs):
    return optimize(
        RUN["method"],
        RUN["preset"],
        RUN["seed"],
        RUN["budget"],
        options=RUN["options"],
        evaluator=ev,
        checkpoint_every=RUN["checkpoint_every"],
        progress=False,
        **kwargs,
    )


@pytest.fixture(scope="module")
def ev61():
    return evaluator_for(backend="rnea", n_samples=RUN["n_samples"])


@pytest.fixture(scope="module")
def full_run(ev61, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "run"
    return _tiny_run(ev61, out_dir=out), out


def _assert_same_run(best, full, folder: Path, full_folder: Path) -> None:
    for key in ("B", "C", "best_energy_J", "objective_J", "evaluations", "steps", "complete"):
        assert best[key] == full[key], key
    assert (folder / "history.csv").read_text().splitlines()[0] == (
        (full_folder / "history.csv").read_text().splitlines()[0]
    )
    steps = [r.split(",")[0] for r in (folder / "history.csv").read_text().splitlines()[1:]]
    assert steps == [str(s) for s in range(1, full["steps"] + 1)]
    assert not list(folder.rglob(f"*{uio.TMP_SUFFIX}"))
    for p in folder.rglob("*"):
        if p.is_file():
            assert p.stat().st_mode & 0o777 == uio.FILE_MODE, p


def test_kill_at_each_kind_of_write_point_of_an_optimize_folder(ev61, full_run, tmp_path):
    full, full_folder = full_run
    cache = tmp_path / "jax-cache"
    probe = _worker(tmp_path / "probe", 0, "none", cache)
    assert probe.returncode == 0, probe.stderr
    probed = json.loads(probe.stdout.splitlines()[-1])
    n_writes, paths = probed["writes"], probed["paths"]
    assert n_writes == len(paths) >= 8  # config, a checkpoint and history per step, best.json
    assert {"config.json", "history.csv", "best.json"} <= set(paths), paths
    assert any(p.startswith("checkpoint/") for p in paths), paths
    # 'before' k: the state after k-1 complete writes plus a half-written temp file; 'after'
    # the last write: every file complete (the process dies before it returns).
    # Each case costs a subprocess (seconds of JAX start-up), and the writes repeat per step:
    # the checkpoint and history of step s go through the same code as those of step s + 1. So
    # the kills cover, for every distinct file written, its first write (a folder holding only
    # what came before: nothing, config only, a checkpoint without its history row, ...) and
    # its last (a resume from a run's later checkpoint, and all steps done without best.json),
    # then the last write's 'after'. Every kind of write and every state a resume can start
    # from is still killed; only the repeats of the middle steps are not.
    first = {p: paths.index(p) + 1 for p in paths}
    last = {p: len(paths) - paths[::-1].index(p) for p in paths}
    kills = sorted(set(first.values()) | set(last.values()))
    assert kills[0] == 1 and kills[-1] == n_writes
    cases = [(k, "before") for k in kills] + [(n_writes, "after")]
    for k, mode in cases:
        folder = tmp_path / f"kill-{k}-{mode}"
        killed = _worker(folder, k, mode, cache)
        assert killed.returncode == 137, (k, mode, killed.stderr[-2000:])
        kwargs = {"resume_dir": folder} if uio.holds_run(folder, "optimize") else {}
        best = _tiny_run(ev61, out_dir=folder, **kwargs)
        _assert_same_run(best, full, folder, full_folder)


def test_inconsistent_legacy_checkpoint_is_refused(tmp_path):
    ckpt = tmp_path / "checkpoint"
    ckpt.mkdir()
    save_state(ckpt / "state.npz", {"x": np.zeros(2)})
    history = {k: [0.0] * 10 for k in ("step", "best_f", "mean_f", "n_fev", "n_gev", "wall_s")}
    uio.write_json_atomic(ckpt / "history.json", history)
    uio.write_json_atomic(ckpt / "meta.json", {"step": 15})
    with pytest.raises(ValueError, match="inconsistent: state at step 15, history of 10 steps"):
        base.read_checkpoint(ckpt)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("config.json", b"[]", "config.json is corrupt: expected a JSON object"),
        ("config.json", b'{"run": 5}', "config.json is corrupt: its 'run'"),
        ("config.json", b'{"run": {"meth', r"config.json is corrupt \(not JSON"),
        ("checkpoint/checkpoint.npz", "half", "checkpoint.npz is corrupt or truncated"),
        ("checkpoint/checkpoint.npz", b"PK\x03\x04garbage", "checkpoint.npz is corrupt"),
    ],
)
def test_corrupt_files_of_an_optimize_folder_are_named(
    ev61, full_run, tmp_path, name, content, message
):
    _, full_folder = full_run
    folder = tmp_path / "run"
    shutil.copytree(full_folder, folder)
    path = folder / name
    path.write_bytes(
        path.read_bytes()[: path.stat().st_size // 2] if content == "half" else content
    )
    with pytest.raises(ValueError, match=message):
        _tiny_run(ev61, resume_dir=folder)


def test_corrupt_config_json_through_the_cli(capsys, tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "config.json").write_text("[]")
    code, _, err = _cli(capsys, "optimize", "--resume", str(folder))
    assert code == 2 and f"{folder / 'config.json'} is corrupt" in err


def test_checkpoint_history_is_strict_json_with_null_for_inf(tmp_path):
    problem = BoxProblem(
        lower=np.zeros(2), upper=np.ones(2), fun=lambda z: jnp.full(z.shape[:1], jnp.nan)
    )
    cfg = cmaes.Config(population_size=6, max_generations=3)
    key = np.array([0, 1], np.uint32)
    full = base.run(cmaes, key, problem, cfg, max_steps=3)
    assert np.all(np.isinf(full.history["best_f"]))  # NaN is never a best value
    base.run(cmaes, key, problem, cfg, max_steps=2, checkpoint_dir=tmp_path, checkpoint_every=1)
    with np.load(tmp_path / base.CHECKPOINT_FILE) as data:
        meta = _strict(str(data["__meta__"]))
    assert meta["history"]["best_f"] == [None] * meta["step"] and meta["step"] >= 1
    resumed = base.run(cmaes, key, problem, cfg, max_steps=3, checkpoint_dir=tmp_path)
    np.testing.assert_array_equal(resumed.history["best_f"], full.history["best_f"])


# ---- run/reproduce folders: kills, corrupt results.json, resume after a config change --------


def _tiny_experiment(**tables) -> ex.Experiment:
    data = {
        "name": "faults",
        "task": {"n_samples": 61},
        "optimize": {"presets": []},
        "sensitivity": {"presets": []},
        "stepsize": {"presets": []},
        "export": {"rate_hz": 5.0},
        # the simulation stage writes through the same atomic writer; rerunning it at every
        # kill point would cost minutes (test_reproduce runs it end to end)
        "simulation": {"run": False},
        "identify": {"run": False},  # minutes of compilation; test_reproduce runs it
    }
    for key, value in tables.items():
        data[key] = {**data.get(key, {}), **value}
    return ex.from_dict(data)


class _Killed(BaseException):
    """A kill in process: nothing after the k-th write runs (no handler catches it)."""


def _results_numbers(results: dict) -> dict:
    return {
        "references": {k: v["energy_J"] for k, v in results["references"].items()},
        "stages": sorted(results["stages"]),
        "trajectories": results["trajectories"],
    }


def test_kill_at_every_write_point_of_an_experiment_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "1")  # every write in this process, where it is faulty
    experiment = _tiny_experiment()
    full = runner.run_experiment(experiment, tmp_path / "full", progress=False)
    real = uio.write_bytes_atomic
    count = {"n": 0, "k": 0}

    def faulty(path, data):
        count["n"] += 1
        if count["n"] == count["k"]:
            Path(str(path) + uio.TMP_SUFFIX).write_bytes(data[: len(data) // 2])
            raise _Killed
        return real(path, data)

    monkeypatch.setattr(uio, "write_bytes_atomic", faulty)
    runner.run_experiment(experiment, tmp_path / "count", progress=False)
    n_writes = count["n"]
    for k in range(1, n_writes + 1):
        folder = tmp_path / f"kill-{k}"
        count.update(n=0, k=k)
        with pytest.raises(_Killed):
            runner.run_experiment(experiment, folder, progress=False)
        count.update(n=0, k=0)
        resume = uio.holds_run(folder, "experiment")
        results = runner.run_experiment(experiment, folder, resume=resume, progress=False)
        assert _results_numbers(results) == _results_numbers(full), k
        assert not list(folder.rglob(f"*{uio.TMP_SUFFIX}")), k


def test_a_stage_failing_in_its_own_process_is_named_and_the_run_resumes(tmp_path, monkeypatch):
    """Stages side by side (pipeline/schedule.py): the figures stage's process fails (matplotlib
    refuses the backend it is given), the export stage beside it finishes and is saved, the
    error names the stage; the resumed run's numbers are those of one stage after another."""
    experiment = _tiny_experiment()
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "1")
    one_at_a_time = runner.run_experiment(experiment, tmp_path / "sequential", progress=False)
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "2")
    monkeypatch.setenv("MPLBACKEND", "no-such-backend")  # read by the spawned process only
    folder = tmp_path / "run"
    with pytest.raises(ValueError, match="no-such-backend") as err:
        runner.run_experiment(experiment, folder, progress=False)
    assert "in the figures stage's process" in "".join(getattr(err.value, "__notes__", []))
    partial = json.loads((folder / "results.json").read_text())
    assert sorted(partial["stages"]) == ["export", "references"]
    assert partial["trajectories"] == one_at_a_time["trajectories"]
    monkeypatch.delenv("MPLBACKEND")
    resumed = runner.run_experiment(experiment, folder, resume=True, progress=False)
    assert _results_numbers(resumed) == _results_numbers(one_at_a_time)
    assert list(resumed["stages"]) == list(one_at_a_time["stages"])  # in the stages' order
    assert len(resumed["part_wall_s"]) == 2 and resumed["total_wall_s"] == sum(
        resumed["part_wall_s"]
    )
    for name in one_at_a_time["trajectories"]:
        for suffix in (".csv", ".json"):
            a = (tmp_path / "sequential" / "trajectories" / f"{name}{suffix}").read_bytes()
            assert (folder / "trajectories" / f"{name}{suffix}").read_bytes() == a, name


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b'{"config": 5}', "results.json is corrupt: its 'config'"),
        (b"[]", "results.json is corrupt: expected a JSON object"),
        (b'{"config": {"na', "results.json is corrupt \\(not JSON"),
    ],
)
def test_corrupt_results_json_is_named(tmp_path, content, message):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "results.json").write_bytes(content)
    with pytest.raises(ValueError, match=message):
        runner.run_experiment(_tiny_experiment(), folder, resume=True, progress=False)


def test_resume_accepts_changes_to_stages_not_started_and_notes_once(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BAXTER_JAX_WORKERS", "1")  # the patched stages run in this process
    experiment = _tiny_experiment()
    references = runner.STAGE_FUNCTIONS["references"]

    def noisy_references(run):  # as the paper-t5 box does: the same note from many evaluations
        for _ in range(4):
            warnings.warn(
                "coefficients outside the study's bounds (Eqs. 11-15): B of e1", stacklevel=1
            )
        references(run)

    def killed(run):
        raise _Killed

    monkeypatch.setitem(runner.STAGE_FUNCTIONS, "references", noisy_references)
    monkeypatch.setitem(runner.STAGE_FUNCTIONS, "figures", killed)
    folder = tmp_path / "run"
    with pytest.raises(_Killed):
        runner.run_experiment(experiment, folder, progress=True)
    err = capsys.readouterr().err
    assert err.count("coefficients outside the study's bounds") == 1
    monkeypatch.undo()
    results = json.loads((folder / "results.json").read_text())
    assert results["stages"]["references"]["notes"] == [
        "coefficients outside the study's bounds (Eqs. 11-15): B of e1"
    ]
    # export is done: its table may not change; the task neither (every stage depends on it)
    for change in ({"export": {"rate_hz": 10.0}}, {"task": {"n_samples": 81}}):
        with pytest.raises(ValueError, match="it is a different experiment"):
            runner.run_experiment(_tiny_experiment(**change), folder, resume=True, progress=False)
    # the step-size table belongs to a stage not started: a fixed typo there is accepted
    changed = _tiny_experiment(stepsize={"options": {"n_sobol": 16}})
    results = runner.run_experiment(changed, folder, resume=True, progress=False)
    assert results["stages"]["report"]["status"] == "done"
    assert results["config"]["stepsize"]["options"] == {"n_sobol": 16}


# ---- 4 and 5. non-finite results are never numbers; peaks at every batch size -----------------


@pytest.mark.parametrize("time_block", [None, 16])
def test_nan_peaks_at_every_batch_size(time_block):
    ev = Evaluator(Task(n_samples=61), dtype="float32", time_block=time_block)
    B, C = NOMINAL
    C = C.copy()
    C[0] = 50.0  # t^C overflows float32: every sample of S0 is NaN
    report = jax.jit(ev.report)  # the optimizers' path: one batch of any size, no padding
    for n in (1, 16):
        r = report(jnp.tile(jnp.asarray(B), (n, 1)), jnp.tile(jnp.asarray(C), (n, 1)))
        assert np.all(np.isnan(r.peak_abs_torque_Nm[:, 0])), n
        assert np.all(np.isnan(r.peak_abs_velocity_rad_s[:, 0])), n
        assert not r.torque_limit_ok.any() and not r.velocity_limit_ok.any(), n
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        record = evaluate_record(ev, B, C)
    assert not record["finite"] and not feasible(record)


def test_evaluate_of_a_nan_result_exits_1_with_strict_json(capsys):
    C = ",".join(["50"] + [f"{c:g}" for c in NOMINAL[1][1:]])
    B = ",".join(f"{b:g}" for b in NOMINAL[0])
    code, out, _ = _cli(capsys, "evaluate", "--B", B, "--C", C, "--samples", "121", "--json")
    record = _strict(out)
    assert code == 1 and record["energy_J"] is None and record["finite"] is False


def test_strict_json_writer_has_one_encoding_for_non_finite(tmp_path):
    obj = {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": {"d": (math.nan,)}}
    assert _strict(uio.dumps_strict(obj)) == {"a": None, "b": [None, None, 1.5], "c": {"d": [None]}}
    uio.write_json_atomic(tmp_path / "x.json", obj)
    assert _strict((tmp_path / "x.json").read_text())["a"] is None


# ---- 6. under-resolved time grids -------------------------------------------------------------


@pytest.mark.parametrize("option", [("--samples", "2"), ("--samples", "3"), ("--tf", "1e9")])
def test_evaluate_warns_with_the_numbers_on_an_unresolved_grid(capsys, option):
    code, out, err = _cli(capsys, "evaluate", *option, "--json")
    record = _strict(out)
    assert "warning: the time grid does not resolve this move" in err and " deg " in err
    assert record["time_grid_ok"] is False and record["largest_angle_step_deg"] > 60
    assert code == 0


def test_a_move_within_one_time_step_is_not_feasible(ev61):
    B, C = (v.copy() for v in NOMINAL)
    B[0] = 1e6
    ev = evaluator_for(backend="rnea", n_samples=1201)
    record = evaluate_record(ev, B, C)
    assert record["time_grid_ok"] is False and not feasible(record)
    assert evaluate_record(ev, *NOMINAL)["time_grid_ok"] is True


# ---- 8. resume refuses explicit options that differ from the stored run -----------------------


def test_resume_refuses_explicit_options_equal_to_the_defaults(capsys, tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    model = {"backend": "rnea", "dtype": "float32", "t_final_s": 8.0, "n_samples": 101}
    uio.write_json_atomic(
        folder / "config.json", {"run": {"method": "ga", "model": model}, "parts": []}
    )
    args = ["optimize", "--resume", str(folder), "--tf", "12", "--samples", "1201"]
    code, _, err = _cli(capsys, *args)
    assert code == 2 and "--tf 12.0 (stored 8.0)" in err and "--samples 1201 (stored 101)" in err


# ---- 9. the smaller items -----------------------------------------------------------------------


def test_infinite_options_are_refused():
    with pytest.raises(ValueError, match="mutation_scale"):
        ga.Config(mutation_scale=math.inf)
    with pytest.raises(ValueError, match="mutation_scale"):
        ga.Config.from_dict({"mutation_scale": math.inf})


def test_penalty_weight_on_paper_is_noted(capsys, tmp_path, monkeypatch):
    from baxter_jax.studies import optimization  # the command imports optimize when it runs

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optimization, "optimize", interrupted)
    code, _, err = _cli(capsys, "optimize", "--method", "ga", "--penalty-weight", "50")
    assert code == 130
    assert "note: --penalty-weight applies to the strict preset only; ignored on 'paper'" in err


def test_model_write_check_runs_the_check(capsys, monkeypatch):
    from baxter_jax.physics import model, scene

    for module, generator in ((model, "mjcf_xml"), (scene, "scene_xml")):  # both assets
        monkeypatch.setattr(module, "write_asset", lambda m=module: f"written {m.__name__}")
        monkeypatch.setattr(module, generator, lambda *_: "<other/>")
    code, out, _ = _cli(capsys, "model", "--write", "--check")
    assert code == 1 and "written" in out and out.count("DIFFERS") == 2


def test_bench_needs_a_batch_size(capsys):
    code, _, err = _cli(capsys, "bench", "--batches", "")
    assert code == 2 and "--batches needs at least one batch size" in err
