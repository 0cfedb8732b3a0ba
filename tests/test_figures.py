"""Trajectory export (100 Hz CSV + JSON) and the reproduction's PNG figures (baxter_jax.pipeline.figures)."""

from __future__ import annotations

import csv
import json
import math
import re

import matplotlib.image
import numpy as np
import pytest
import scipy.integrate
from conftest import rel_err

from baxter_jax import Evaluator, Task, params
from baxter_jax.pipeline import figures
from baxter_jax.studies.common import evaluator_for
from baxter_jax.studies.export import export_trajectory
from baxter_jax.studies.optimization import HISTORY_COLUMNS, optimize

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SETS = {
    "nominal": params.COEFFICIENT_SETS["nominal"],
    "GA optimum (Table 5)": params.COEFFICIENT_SETS["paper-ga"],
}
NOMINAL = tuple(np.array(x) for x in params.COEFFICIENT_SETS["nominal"])
BAD_SETS = (  # (sets, part of the message)
    ({}, "non-empty dict"),
    ({"short": ((0.01,) * 6, (3.0,) * 6)}, "'short': B must have shape (..., 7)"),
    ({"single": NOMINAL[0]}, "'single' must be a pair (B, C)"),
    ({"low C": (NOMINAL[0], np.full(7, 1.5))}, "'low C': C must be >= 2"),
    ({"batch": (np.ones((2, 7)) * 0.01, np.ones((2, 7)) * 3.0)}, "must have shape (7,)"),
)


@pytest.fixture(scope="module")
def ev_1201():
    return Evaluator(dtype="float64")  # the default task: t_f = 12 s, 1201 samples


@pytest.fixture(scope="module")
def ev_small():
    return Evaluator(Task(n_samples=61), dtype="float64")


@pytest.fixture(scope="module")
def exported(ev_1201, tmp_path_factory):
    stem = tmp_path_factory.mktemp("export") / "sub" / "paper.nominal"
    record = export_trajectory(ev_1201, *NOMINAL, stem, label="nominal")
    with open(stem.with_name("paper.nominal.csv"), newline="") as fh:
        rows = list(csv.reader(fh))
    with open(stem.with_name("paper.nominal.json")) as fh:
        on_disk = json.load(fh)
    return record, on_disk, rows[0], np.array(rows[1:], dtype=np.float64)


def _s_curve_deg(B, C, t):
    """docs/trajectories.md by hand: theta(t) = A tanh(B t^C) + D and its time derivative, (T, 7) in deg."""
    A = np.subtract(params.END_DEG, params.START_DEG)
    tc = t[:, None] ** C
    theta = A * np.tanh(B * tc) + np.array(params.START_DEG)
    theta_dot = A * B * C * t[:, None] ** (C - 1) / np.cosh(B * tc) ** 2
    return theta, theta_dot


def test_export_csv_header_and_100hz_grid(exported):
    record, on_disk, header, table = exported
    joints = [name.upper() for name in params.JOINT_NAMES]
    expected = ["t_s"] + [
        f"{q}_{j}_{unit}"
        for q, unit in (("q", "rad"), ("qd", "rad_s"), ("qdd", "rad_s2"), ("tau", "Nm"))
        for j in joints
    ]
    assert header == expected == record["csv_columns"]
    assert header[1] == "q_S0_rad" and header[-1] == "tau_W2_Nm"
    assert table.shape == (1201, 1 + 4 * 7)
    np.testing.assert_array_equal(table[:, 0], np.arange(1201) / 100.0)  # 0, 0.01, ..., 12
    assert table[0, 0] == 0.0 and table[-1, 0] == 12.0 and table[1, 0] == 0.01
    assert record == on_disk
    assert record["csv_file"] == "paper.nominal.csv" and record["rate_hz"] == 100.0
    assert record["n_samples"] == 1201


def test_export_angles_follow_the_analytic_s_curve(exported):
    _, _, _, table = exported
    t = table[:, 0]
    theta, theta_dot = _s_curve_deg(*NOMINAL, t)
    q, qd = table[:, 1:8], table[:, 8:15]
    np.testing.assert_allclose(q[0], np.radians(params.START_DEG), rtol=1e-14, atol=0)
    np.testing.assert_allclose(q[-1], np.radians(theta[-1]), rtol=1e-13, atol=0)
    np.testing.assert_allclose(q, np.radians(theta), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(qd, np.radians(theta_dot), rtol=1e-10, atol=1e-14)
    assert np.all(qd[0] == 0.0)


def test_export_torques_match_an_independent_mjx_evaluator(exported, mjx64):
    _, _, _, table = exported
    ref = mjx64.trajectory(*NOMINAL)
    assert mjx64.backend == "mjx" and ref["tau_Nm"].shape == (1201, 7)
    tau = table[:, 22:29]
    assert max(rel_err(tau[k], ref["tau_Nm"][k]) for k in range(1201)) <= 1e-9
    np.testing.assert_allclose(table[:, 15:22], ref["qdd_rad_s2"], rtol=1e-12, atol=1e-14)


def test_export_json_report_equals_evaluate(exported, ev_1201):
    record, _, _, _ = exported
    report = ev_1201.evaluate(*NOMINAL)
    assert record["label"] == "nominal"
    assert record["B"] == list(params.NOMINAL_B) and record["C"] == list(params.NOMINAL_C)
    assert record["task"] == {
        "start_deg": list(params.START_DEG),
        "end_deg": list(params.END_DEG),
        "t_final_s": 12.0,
    }
    assert record["energy_J"] == pytest.approx(float(report.energy_J), rel=1e-12)
    for key in (
        "energy_per_joint_J",
        "peak_abs_torque_Nm",
        "peak_abs_velocity_rad_s",
        "arrival_error_deg",
    ):
        np.testing.assert_allclose(record[key], getattr(report, key), rtol=1e-12, atol=1e-15)
        assert len(record[key]) == 7
    for key in ("torque_limit_ok", "velocity_limit_ok", "arrival_ok"):
        assert record[key] is bool(getattr(report, key))
    assert record["settings"] == ev_1201.settings()


def test_export_at_another_rate_resamples(exported, ev_1201, tmp_path):
    record = export_trajectory(ev_1201, *NOMINAL, tmp_path / "n", rate_hz=2.5)
    table = np.loadtxt(tmp_path / "n.csv", delimiter=",", skiprows=1)
    assert table.shape == (31, 29) and record["n_samples"] == 31
    np.testing.assert_array_equal(table[:, 0], np.arange(31) / 2.5)
    theta, _ = _s_curve_deg(*NOMINAL, table[:, 0])
    np.testing.assert_allclose(table[:, 1:8], np.radians(theta), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(table[:, 1:], exported[3][::40, 1:], rtol=1e-12, atol=1e-12)
    assert record["energy_J"] == exported[0]["energy_J"]  # the evaluator's own grid


def test_power_plot_energies_are_the_evaluators(exported, ev_1201):
    record = exported[0]
    per_joint = figures._energy_per_joint_J(ev_1201, ev_1201.trajectory(*NOMINAL))
    np.testing.assert_allclose(per_joint, record["energy_per_joint_J"], rtol=1e-12, atol=1e-15)
    positive = Evaluator(dtype="float64", energy_measure="positive")
    traj = ev_1201.trajectory(*NOMINAL)
    power = traj["tau_Nm"] * traj["qd_rad_s"]
    expected = scipy.integrate.trapezoid(np.maximum(power, 0.0), traj["t_s"], axis=0)
    np.testing.assert_allclose(
        figures._energy_per_joint_J(positive, traj), expected, rtol=1e-12, atol=1e-15
    )


@pytest.mark.parametrize("rate", [0.0, -100.0, math.nan, math.inf, 7.3, 0.01])
def test_export_rejects_a_bad_rate(ev_small, tmp_path, rate):
    with pytest.raises(ValueError, match="rate_hz|not a positive integer"):
        export_trajectory(ev_small, *NOMINAL, tmp_path / "x", rate_hz=rate)
    assert not list(tmp_path.iterdir())


def test_export_rejects_a_batch(ev_small, tmp_path):
    with pytest.raises(ValueError, match="one coefficient set"):
        export_trajectory(ev_small, np.full((2, 7), 0.01), np.full((2, 7), 3.0), tmp_path)


def _check_png(path, figsize):
    assert path.read_bytes()[:8] == PNG_MAGIC
    w, h = figsize
    assert matplotlib.image.imread(path).shape == (h * figures.DPI, w * figures.DPI, 4)


@pytest.mark.parametrize(
    "plot", [figures.plot_trajectories, figures.plot_torques, figures.plot_power]
)
def test_trajectory_plots_write_pngs(ev_small, tmp_path, plot):
    out = plot(ev_small, SETS, tmp_path / "new" / "fig.png", figsize=(6, 7))
    assert out == tmp_path / "new" / "fig.png"
    _check_png(out, (6, 7))


@pytest.mark.parametrize("sets, message", BAD_SETS)
@pytest.mark.parametrize(
    "plot", [figures.plot_trajectories, figures.plot_torques, figures.plot_power]
)
def test_trajectory_plots_reject_bad_sets(ev_small, tmp_path, plot, sets, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        plot(ev_small, sets, tmp_path / "fig.png")
    assert not (tmp_path / "fig.png").exists()


def test_torque_plot_rejects_a_bad_view_fraction(ev_small, tmp_path):
    with pytest.raises(ValueError, match="limit_view_fraction"):
        figures.plot_torques(ev_small, SETS, tmp_path / "fig.png", limit_view_fraction=2.0)


@pytest.fixture(scope="module")
def history(tmp_path_factory):
    out = tmp_path_factory.mktemp("ga") / "run"
    optimize(
        "ga",
        "paper",
        0,
        200,
        options={"population_size": 20},
        evaluator=evaluator_for(n_samples=121),
        out_dir=out,
        progress=False,
    )
    return out / "history.csv"


def test_convergence_plot_reads_a_real_history(history, tmp_path):
    with open(history, newline="") as fh:
        assert tuple(next(csv.reader(fh))) == HISTORY_COLUMNS
    assert set(figures.CONVERGENCE_COLUMNS) <= set(HISTORY_COLUMNS)
    out = figures.plot_convergence(
        {"GA seed 0": history, "GA again": str(history)},
        tmp_path / "conv" / "c.png",
        reference_lines={"nominal": 29.771, "Table 5 GA": params.STUDY_GA_ENERGY_J},
        figsize=(8, 3),
    )
    _check_png(out, (8, 3))


def test_convergence_plot_rejects_bad_input(history, tmp_path):
    no_wall = tmp_path / "no_wall.csv"
    with open(history, newline="") as fh:
        rows = [row[:-1] for row in csv.reader(fh)]
    with open(no_wall, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    header_only = tmp_path / "header_only.csv"
    header_only.write_text(",".join(HISTORY_COLUMNS) + "\n")
    cases = (
        ({"run": no_wall}, None, rf"{no_wall} lacks the column\(s\) \['wall_s'\]"),
        ({"run": tmp_path / "nothing.csv"}, None, "nothing.csv does not exist"),
        ({"run": header_only}, None, "header_only.csv has no rows"),
        ({}, None, "non-empty dict"),
        ({"run": history}, {"nominal": math.nan}, "reference_lines must be finite"),
    )
    for histories, refs, message in cases:
        with pytest.raises(ValueError, match=message):
            figures.plot_convergence(histories, tmp_path / "c.png", reference_lines=refs)
    assert not (tmp_path / "c.png").exists()


def test_energy_bars(tmp_path):
    values = {"study nominal": params.STUDY_NOMINAL_ENERGY_J, "ours nominal": 29.77, "GA": 23.7}
    out = figures.plot_energy_bars(values, tmp_path / "b" / "bars.png", title="E", figsize=(5, 3))
    _check_png(out, (5, 3))
    default = figures.plot_energy_bars(values, tmp_path / "default.png")
    assert default.read_bytes()[:8] == PNG_MAGIC
    for bad, message in (
        ({}, "non-empty dict"),
        ({"a": 1.0, "b": math.inf}, r"not finite: \['b'\]"),
        ({"a": "many"}, "must be numbers"),
    ):
        with pytest.raises(ValueError, match=message):
            figures.plot_energy_bars(bad, tmp_path / "x.png")
