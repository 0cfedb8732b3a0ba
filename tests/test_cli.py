"""The baxter-jax command line, run as a user runs it (a subprocess)."""

import json
import subprocess
import sys

import pytest

from baxter_jax import params


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "baxter_jax.cli", *args], check=False, capture_output=True, text=True
    )


# Every command's --help and an argument error, parsed in one process; then the heavy modules
# it imported: a parser built from light modules only (baxter_jax.choices, params, util.io).
_PARSE_EVERY_COMMAND = """
import argparse, contextlib, io, json, sys
from baxter_jax.cli.app import build_parser

parser = build_parser()
(commands,) = (a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))
codes = {}
for argv in (["--help"], *([name, "--help"] for name in commands), ["evaluate", "--tf", "-3"]):
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            parser.parse_args(argv)
        except SystemExit as err:
            codes[" ".join(argv)] = err.code
print(json.dumps({"codes": codes, "heavy": [m for m in ("jax", "mujoco") if m in sys.modules]}))
"""


def test_parsing_imports_neither_jax_nor_mujoco():
    out = subprocess.run(
        [sys.executable, "-c", _PARSE_EVERY_COMMAND], check=True, capture_output=True, text=True
    )
    record = json.loads(out.stdout)
    assert record["heavy"] == []
    codes = record["codes"]
    assert codes.pop("evaluate --tf -3") == 2  # the usage error's exit status
    assert "identify --help" in codes and set(codes.values()) == {0}
    top = _run("--help")
    assert top.returncode == 0 and "evaluate" in top.stdout


def test_the_parsers_names_are_the_registries():
    """choices.py names the optimizers that studies/optimization.py runs (the CLI reads it)."""
    from baxter_jax import choices
    from baxter_jax.optim import cmaes, ga, multistart
    from baxter_jax.studies import optimization

    assert tuple(optimization.METHODS) == choices.OPTIMIZERS
    assert tuple(m.name for m in (ga, cmaes, multistart)) == choices.OPTIMIZERS


def test_evaluate_json_is_one_object_with_every_field():
    out = _run("evaluate", "--json", "--device", "cpu", "--coeffs", "nominal")
    assert out.returncode == 0, out.stderr
    record = json.loads(out.stdout)  # the whole of stdout is one JSON object
    for key in (
        "energy_per_joint_J",
        "peak_abs_torque_Nm",
        "peak_abs_velocity_rad_s",
        "arrival_error_deg",
    ):
        assert len(record[key]) == 7
    for key in ("torque_limit_ok", "velocity_limit_ok", "arrival_ok"):
        assert record[key] is True
    # float32 energy of the nominal trajectory vs the study's value that k was calibrated to
    assert record["energy_J"] == pytest.approx(params.STUDY_NOMINAL_ENERGY_J, rel=1e-5)
    assert record["energy_J"] == pytest.approx(sum(record["energy_per_joint_J"]), rel=1e-6)
    assert record["settings"]["dtype"] == "float32" and record["device"]["backend"] == "cpu"
    assert record["versions"]["mujoco"] == "4.0.1" and record["versions"]["mujoco-mjx"] == "3.17.0"


def test_evaluate_table_with_explicit_coefficients_out_of_bounds():
    B = ",".join(["0.03"] + ["0.017"] * 6)
    C = ",".join(["3.0"] * 7)
    out = _run("evaluate", "--B", B, "--C", C, "--tf", "10", "--samples", "601", "--no-spring")
    assert out.returncode == 0, out.stderr
    assert "total energy:" in out.stdout and "spring k = 0 N/m" in out.stdout
    assert "note: outside the study's bounds (Eqs. 11-15): B of s0" in out.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ("evaluate", "--B", "1,2,x,4,5,6,7", "--C", "3,3,3,3,3,3,3"),
            "expected 7 comma-separated numbers",
        ),
        (("evaluate", "--B", "0.01,0.01", "--C", "3,3,3,3,3,3,3"), "got 2"),
        (
            ("evaluate", "--B", "0.017,0.017,0.017,0.017,0.017,0.017,0.017"),
            "--B and --C go together",
        ),
        (("evaluate", "--B", "nan,1,1,1,1,1,1", "--C", "3,3,3,3,3,3,3"), "finite"),
        (("evaluate", "--coeffs", "optimal"), "invalid choice: 'optimal'"),
        (("evaluate", "--backend", "pinocchio"), "invalid choice: 'pinocchio'"),
        (("evaluate", "--tf", "-3"), "expected a finite number > 0"),
        (("evaluate", "--samples", "1"), "integer >= 2"),
        (("evaluate", "--spring-stiffness", "abc"), "expected a number"),
        (("evaluate", "--no-spring", "--spring-stiffness", "3"), "not allowed with argument"),
        (
            ("evaluate", "--C", "3,3,3,3,3,3,1.5", "--B", "0.01,0.01,0.01,0.01,0.01,0.01,0.01"),
            "C must be >= 2",
        ),
        (("frobnicate",), "invalid choice: 'frobnicate'"),
        (("bench", "--batches", "10,x"), "comma-separated integers"),
        (("bench", "--backends", "pinocchio"), "unknown backend"),
    ],
)
def test_bad_input_is_a_clear_error(args, message):
    out = _run(*args)
    assert out.returncode == 2
    assert message in out.stderr


def test_model_check_and_print():
    assert _run("model", "--check").returncode == 0
    out = _run("model")
    assert out.returncode == 0 and out.stdout.startswith("<!-- Generated by baxter_jax/model.py")


def test_evaluate_of_a_non_finite_result_fails_with_strict_json():
    """C = 50 overflows t^C in float32: no NaN is printed as a number, and the exit code says so."""
    out = _run("evaluate", "--B", ",".join(["0.0172"] * 7), "--C", ",".join(["50"] * 7), "--json")
    assert out.returncode == 1
    record = json.loads(out.stdout)  # strict: NaN would not parse with parse_constant raising
    assert record["finite"] is False and record["energy_J"] is None
    json.loads(out.stdout, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
