"""`baxter-jax sensitivity` and the energy's sensitivity functions (baxter_jax/studies/sensitivity.py).

Exactness is claimed in float64 on a coarse time grid (121 samples), where the energy is the same
smooth function of B and C as on the default grid; one end-to-end energy run uses the CLI's own
default evaluator.
"""

import argparse
import io
import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from baxter_jax import Evaluator, Task
from baxter_jax.cli import main
from baxter_jax.problem import SCALE as VARIABLE_SCALE
from baxter_jax.problem import VARIABLE_NAMES
from baxter_jax.sensitivity import GradientResult, SobolResult
from baxter_jax.sensitivity.analytic import ishigami_dgsm, ishigami_indices
from baxter_jax.studies.sensitivity import (
    ProgressBar,
    build_record,
    energy_box,
    energy_gradient_sensitivity,
    energy_sobol,
    gradient_confidence,
    study_claims,
    write_outputs,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GRAD_CHUNK = 8  # every energy_and_grad call below has this shape: one compilation
EVAL_CHUNK = 32


@pytest.fixture(scope="module")
def ev121():
    return Evaluator(
        Task(n_samples=121), dtype="float64", chunk_size=EVAL_CHUNK, grad_chunk_size=GRAD_CHUNK
    )


@pytest.fixture(scope="module")
def grad_result(ev121):
    return energy_gradient_sensitivity("paper", 16, seed=3, evaluator=ev121)


@pytest.fixture(scope="module")
def sobol_result(ev121):
    return energy_sobol("paper", 8, seed=2, n_bootstrap=50, evaluator=ev121)


def _cli_json(capsys, *args):
    assert main(["sensitivity", *args, "--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)  # the whole of stdout is one JSON object


def _is_png(path):
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG_MAGIC)


# ---- ishigami through the command path --------------------------------------------------------


def test_ishigami_sobol_json_as_a_user_runs_it():
    out = subprocess.run(
        [sys.executable, "-m", "baxter_jax.cli", "sensitivity", "--method", "sobol"]
        + ["--function", "ishigami", "--samples", "4096", "--json"],
        check=False,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    rec = json.loads(out.stdout)
    s1, st = ishigami_indices()
    assert rec["names"] == ["x1", "x2", "x3"] and rec["n_evaluations"] == 4096 * 5
    np.testing.assert_allclose(rec["first_order"], s1, atol=0.02)
    np.testing.assert_allclose(rec["total"], st, atol=0.02)
    for key in ("first_order_ci", "total_ci"):
        ci = np.array(rec[key])
        assert ci.shape == (3, 2) and np.all(ci[:, 0] < ci[:, 1])
    assert rec["max_abs_error"] < 0.02
    assert rec["rankings"]["total"] == ["x1", "x2", "x3"]


def test_ishigami_gradient_json(capsys):
    rec = _cli_json(capsys, "--method", "gradient", "--function", "ishigami", "--samples", "4096")
    np.testing.assert_allclose(rec["dgsm"], ishigami_dgsm(), rtol=0.02)
    for key in ("mean", "mean_abs", "std", "quantiles"):
        assert key in rec["raw"]
    assert rec["scaled"] is None and len(rec["total_index_bound"]) == 3
    assert np.array(rec["ci"]["total_index_bound_ci"]).shape == (3, 2)
    assert rec["rankings"]["raw_mean_abs"][0] == "x2"


def test_ishigami_out_dir_and_text_summary(capsys, tmp_path):
    for method in ("sobol", "gradient"):
        out_dir = tmp_path / method
        args = ["sensitivity", "--method", method, "--function", "ishigami", "--samples", "512"]
        assert main([*args, "--out", str(out_dir)]) == 0
        text = capsys.readouterr().out
        assert "ranking by" in text and "analytic" in text
        rec = json.loads((out_dir / "results.json").read_text())
        config = json.loads((out_dir / "config.json").read_text())
        assert rec["method"] == method and config["options"]["samples"] == 512
        assert {"versions", "device", "command", "date_utc"} <= set(config)
        lines = (out_dir / "results.csv").read_text().splitlines()
        assert len(lines) == 4 and lines[1].startswith("x1,")
        pngs = list(out_dir.glob("*.png"))
        assert len(pngs) == 1 and all(_is_png(p) for p in pngs)


# ---- energy: gradient sensitivity -----------------------------------------------------------


def test_energy_gradient_result(grad_result):
    r = grad_result
    assert isinstance(r, GradientResult) and r.names == VARIABLE_NAMES
    lo, hi = energy_box("paper")
    np.testing.assert_array_equal(r.lower, lo)
    np.testing.assert_array_equal(r.upper, hi)
    assert np.all((r.points >= lo) & (r.points <= hi))
    for arr in (r.values, r.gradients, r.raw.quantiles, r.dgsm, r.total_index_bound):
        assert np.all(np.isfinite(arr))
    np.testing.assert_allclose(r.scale, VARIABLE_SCALE)
    np.testing.assert_allclose(r.scaled.mean, r.raw.mean / VARIABLE_SCALE, rtol=1e-12)
    ci = gradient_confidence(r, n_bootstrap=20)
    raw_ci = np.array(ci["raw_mean_abs_ci"])
    assert raw_ci.shape == (14, 2) and np.all(raw_ci[:, 0] <= r.raw.mean_abs)


def test_energy_gradients_equal_central_differences(ev121, grad_result):
    """Exact gradients at three sampled box points vs central differences of Evaluator.evaluate."""
    x0 = grad_result.points[:3]
    h = 1e-6 * x0  # relative steps, as in tests/test_energy.py
    pts = np.concatenate(
        [np.concatenate([x + np.diag(s), x - np.diag(s)]) for x, s in zip(x0, h, strict=True)]
    )  # (3 * 28, 14)
    e = ev121.evaluate(pts[:, :7], pts[:, 7:]).energy_J.reshape(3, 28)
    fd = (e[:, :14] - e[:, 14:]) / (2 * h)
    np.testing.assert_allclose(grad_result.gradients[:3], fd, rtol=2e-6, atol=1e-7)


@pytest.mark.parametrize("preset", ["paper", "paper-t5"])
def test_energy_and_gradient_finite_at_box_corners(ev121, preset):
    """No NaN/inf at 16 random corners of the 2^14 plus the all-lower and all-upper corners."""
    lo, hi = energy_box(preset)
    bits = np.random.default_rng(7).integers(0, 2, size=(16, 14)).astype(bool)
    bits = np.vstack([bits, np.zeros(14, bool), np.ones(14, bool)])
    corners = np.where(bits, hi, lo)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # paper-t5 corners lie outside Eqs. 11-15 by design
        e, g_b, g_c = ev121.energy_and_grad(corners[:, :7], corners[:, 7:])
    assert e.shape == (18,) and np.all(np.isfinite(e)) and np.all(e > 0)
    assert np.all(np.isfinite(g_b)) and np.all(np.isfinite(g_c))


# ---- energy: Sobol' indices -------------------------------------------------------------------


def test_energy_sobol_runs_with_finite_indices_and_constraints(sobol_result):
    r = sobol_result
    assert isinstance(r, SobolResult) and r.names == VARIABLE_NAMES
    assert r.n_evaluations == 8 * 16 and r.preset == "paper"
    for arr in (r.first_order, r.total, r.first_order_ci, r.total_ci):
        assert np.all(np.isfinite(arr))
    assert r.first_order.shape == (14,) and r.total_ci.shape == (14, 2)
    assert np.all(r.total_ci[:, 0] <= r.total) and np.all(r.total <= r.total_ci[:, 1])
    c = r.constraints
    assert c["n_points"] == 128
    f = c["feasible_fraction"]
    assert all(0.0 <= f[k] <= 1.0 for k in ("torque", "velocity", "arrival", "all"))
    assert f["all"] <= min(f["torque"], f["velocity"], f["arrival"])
    assert len(c["violation_fraction_per_joint"]["arrival"]) == 7
    d = json.loads(json.dumps(r.to_dict()))
    assert d["constraints"]["n_points"] == 128 and len(d["total"]) == 14


def test_energy_outputs_written(tmp_path, grad_result, sobol_result, capsys):
    """results.json, results.csv, config.json and the PNGs (dE/dB and dE/dC panels, Sobol' bars)."""
    for method, result in (("gradient", grad_result), ("sobol", sobol_result)):
        args = argparse.Namespace(
            method=method, function="energy", preset="paper", seed=0, n_bootstrap=20
        )
        rec = build_record(
            "energy",
            method,
            result,
            Evaluator(Task(n_samples=121), dtype="float64"),
            wall_s=1.0,
            preset="paper",
            seed=0,
            n_bootstrap=20,
        )
        json.dumps(rec)
        assert set(rec["claims"]) >= ({"total"} if method == "sobol" else {"raw_mean_abs"})
        files = write_outputs(tmp_path / method, rec, result, {"options": vars(args)})
        names = {p.name for p in files}
        expected_png = (
            {"sobol.png"} if method == "sobol" else {"gradient_raw.png", "gradient_scaled.png"}
        )
        assert {"results.json", "results.csv", "config.json"} | expected_png == names
        for p in files:
            assert p.stat().st_size > 0
            if p.suffix == ".png":
                assert _is_png(p)
        assert json.loads((tmp_path / method / "results.json").read_text())["names"] == list(
            VARIABLE_NAMES
        )
        rows = (tmp_path / method / "results.csv").read_text().splitlines()
        assert len(rows) == 15 and rows[1].startswith("B_s0,")


def test_energy_sobol_end_to_end_cli(tmp_path, capsys):
    """The CLI with its own default evaluator: one JSON object, the text summary's claims, files."""
    out_dir = tmp_path / "run"
    rec = _cli_json(capsys, "--method", "sobol", "--samples", "4", "--out", str(out_dir))
    assert rec["names"] == list(VARIABLE_NAMES) and rec["n_evaluations"] == 4 * 16
    assert len(rec["first_order"]) == len(rec["total"]) == 14
    assert np.array(rec["first_order_ci"]).shape == (14, 2)
    assert np.all(np.isfinite(rec["total"])) and rec["preset"] == "paper"
    assert set(rec["constraints"]["feasible_fraction"]) == {"torque", "velocity", "arrival", "all"}
    assert {"b_dominates_c", "b1_b2_dominate"} <= set(rec["claims"]["total"])
    assert _is_png(out_dir / "sobol.png")
    config = json.loads((out_dir / "config.json").read_text())
    assert config["options"]["preset"] == "paper" and config["evaluator"]["n_samples"] == 1201


# ---- the study's claims, rankings, progress bar -------------------------------------------------


def test_study_claims_are_computed():
    v = np.linspace(1.0, 0.1, 14)  # B1 > B2 > ... > C7
    c = study_claims(VARIABLE_NAMES, v)
    assert c["b_dominates_c"] and c["every_b_above_every_c"] and c["b1_b2_dominate"]
    assert c["top_two"] == ["B_s0", "B_s1"] and c["rank_of_b2"] == 2
    w = v.copy()
    w[7] = 5.0  # C1 on top
    c = study_claims(VARIABLE_NAMES, w)
    assert not c["b1_b2_dominate"] and c["top_two"] == ["C_s0", "B_s0"] and c["rank_of_b2"] == 3
    assert not c["every_b_above_every_c"]
    w = np.r_[np.full(7, 0.01), np.full(7, 1.0)]
    assert not study_claims(VARIABLE_NAMES, w)["b_dominates_c"]
    ci = np.stack([v - 0.2, v + 0.2], axis=1)  # overlapping intervals
    assert not study_claims(VARIABLE_NAMES, v, ci)["top_two_separated_by_ci"]
    with pytest.raises(ValueError, match="14 variables"):
        study_claims(("x1", "x2", "x3"), [1.0, 2.0, 3.0])


def test_progress_bar_counts_chunks_and_eta():
    stream = io.StringIO()
    bar = ProgressBar("E(x)", 3, unit=" chunks", stream=stream)
    for _ in range(3):
        bar.update()
    text = stream.getvalue()
    assert "1/3 chunks" in text and "ETA" in text and "3/3 chunks" in text and "done" in text


# ---- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--method", "morris", "--samples", "8"), "invalid choice: 'morris'"),
        (("--method", "sobol", "--samples", "8", "--function", "rosenbrock"), "invalid choice"),
        (("--method", "sobol", "--samples", "8", "--preset", "loose"), "invalid choice: 'loose'"),
        (("--method", "sobol", "--samples", "8", "--backend", "pinocchio"), "invalid choice"),
        (("--method", "sobol", "--samples", "1"), "N >= 2, got 1"),
        (("--method", "sobol", "--samples", "2.5"), "expected an integer"),
        (("--method", "sobol", "--samples", "many"), "expected an integer"),
        (("--method", "sobol"), "--samples"),
    ],
)
def test_bad_arguments_exit_2(capsys, args, message):
    with pytest.raises(SystemExit) as err:
        main(["sensitivity", *args])
    assert err.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_values_exit_2_with_a_message(capsys):
    args = ["sensitivity", "--method", "sobol", "--samples", "8", "--function", "ishigami"]
    assert main([*args, "--preset", "paper"]) == 2
    assert "--preset applies to --function energy only" in capsys.readouterr().err


def test_bad_api_input_is_a_value_error(ev121):
    with pytest.raises(ValueError, match="unknown preset 'loose'"):
        energy_gradient_sensitivity("loose", 8, seed=0, evaluator=ev121)
    with pytest.raises(ValueError, match="unknown sampling method 'grid'"):
        energy_gradient_sensitivity("paper", 8, seed=0, method="grid", evaluator=ev121)
    with pytest.raises(ValueError, match=">= 2"):
        energy_sobol("paper", 1, seed=0, evaluator=ev121)
    with pytest.raises(ValueError, match=">= 2"):
        energy_gradient_sensitivity("paper", 1, seed=0, evaluator=ev121)


def test_out_folder_with_results_is_refused_before_any_work(tmp_path, capsys):
    """A folder that already holds files (another run's results) is never written into."""
    (tmp_path / "results.json").write_text('{"config": {}}')
    args = ["sensitivity", "--function", "ishigami", "--method", "sobol", "--samples", "4"]
    assert main([*args, "--out", str(tmp_path)]) == 2
    assert "already holds files" in capsys.readouterr().err
    assert (tmp_path / "results.json").read_text() == '{"config": {}}'
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main([*args, "--out", str(blocker / "sub")]) == 2
    assert "cannot be written" in capsys.readouterr().err
