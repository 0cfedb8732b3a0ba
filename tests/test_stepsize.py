"""The finite-difference step-size study and `baxter-jax stepsize` (baxter_jax/studies/stepsize.py)."""

import json

import jax
import pytest

from baxter_jax.cli import main
from baxter_jax.studies.common import evaluator_for
from baxter_jax.studies.stepsize import CSV_COLUMNS, parse_steps, stepsize_study

SMALL = {"n_sobol": 32, "n_uniform": 0}
D = 14
ROW_FIELDS = set(CSV_COLUMNS) | {"lane_stops", "B", "C"}


@pytest.fixture(scope="module")
def small_evaluator():
    return evaluator_for(dtype="float64", n_samples=121)


@pytest.fixture(scope="module")
def study(small_evaluator):
    return stepsize_study(
        (1e-6, 1e-2),
        n_starts=4,
        max_iterations=60,
        evaluator=small_evaluator,
        options=SMALL,
    )


def test_rows_have_the_fields(study):
    rows = study["rows"]
    assert [r["label"] for r in rows] == ["1e-06", "1e-02", "exact"]
    assert [r["gradient"] for r in rows] == ["forward", "forward", "exact"]
    assert [r["step"] for r in rows] == [1e-6, 1e-2, None]
    for r in rows:
        assert ROW_FIELDS <= set(r)
        assert r["iterations_total"] >= r["iterations_max"] >= 1
        assert r["iterations_mean_per_lane"] == pytest.approx(r["iterations_total"] / 4)
        assert r["wall_s"] > 0 and r["best_energy_J"] > 0
        assert r["evaluations"] == (
            r["trial_evaluations"] + r["line_search_evaluations"] + r["fd_evaluations"]
        )
    assert study["exact"] is rows[-1]
    assert rows[-1]["relative_change_vs_exact"] == 0.0
    assert "h=1e-02" in study["text"] and "exact" in study["text"]


def test_same_start_points(study):
    """Every setting screens the same trial points: the same trial count and start set."""
    assert len({r["trial_evaluations"] for r in study["rows"]}) == 1


def test_fd_at_1e6_matches_exact_energy(study):
    fd = study["rows"][0]
    assert abs(fd["relative_change_vs_exact"]) < 1e-3


def test_fd_costs_d_evaluations_per_gradient(study):
    fd, exact = study["rows"][0], study["rows"][-1]
    assert exact["fd_evaluations"] == 0
    assert fd["fd_evaluations"] == D * fd["gradient_evaluations"]
    # the trajectories are nearly the same, so the extra evaluations are about d per gradient
    extra = fd["evaluations"] - exact["evaluations"]
    assert extra / fd["gradient_evaluations"] == pytest.approx(D, rel=0.15)


def test_float32_is_refused(small_evaluator):
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ValueError, match="float64"):
            stepsize_study((1e-6,), n_starts=1, max_iterations=1, evaluator=small_evaluator)
    finally:
        jax.config.update("jax_enable_x64", True)


@pytest.mark.parametrize("text", ["0", "-1e-6", "abc", "1e-6,x", "", "inf", "2"])
def test_parse_steps_rejects(text):
    with pytest.raises(ValueError, match="step sizes"):
        parse_steps(text)


def test_parse_steps_accepts():
    assert parse_steps("1e-8, 1e-2") == (1e-8, 1e-2)


def test_cli_json_and_out(tmp_path, capsys):
    out = tmp_path / "study"
    # the study fixture's evaluator, lane count and trial points (max_iterations is traced): the
    # command reuses its compiled multistart programs instead of compiling a second set
    args = ["stepsize", "--steps", "1e-6", "--samples", "121", "--n-starts", "4"]
    args += ["--max-iterations", "10", "--option", "n_sobol=32", "--option", "n_uniform=0"]
    rc = main([*args, "--json", "--no-progress", "--out", str(out)])
    assert rc == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert [r["label"] for r in rec["rows"]] == ["1e-06", "exact"]
    assert rec["model"]["dtype"] == "float64" and rec["model"]["n_samples"] == 121
    for name in ("results.json", "results.csv", "config.json", "stepsize.png"):
        assert (out / name).stat().st_size > 0
    config = json.loads((out / "config.json").read_text())
    assert "versions" in config and "device" in config
    assert (out / "results.csv").read_text().splitlines()[0].split(",") == list(CSV_COLUMNS)


@pytest.mark.parametrize("steps", ["0,1e-6", "-1e-3", "abc", "1e-6,,nope"])
def test_cli_bad_steps_exit_2(steps, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["stepsize", f"--steps={steps}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--steps" in err and "step sizes" in err
