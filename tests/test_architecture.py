"""The package's shape: one-way layers (import-linter), no CLI behind `import baxter_jax`, the MJCF
inside the wheel, and no citation of documents users do not get."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
# The project's internal specification (its name spelled in parts, so this file does not cite it)
# and the folder beside the checkout that holds it.
INTERNAL_CITATION = re.compile(r"\b" + "S" + r"PEC(\.md)?\b|\.\./shared")


def _lint(cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"],
        check=False,
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
    )


def test_layers_are_kept():
    out = _lint(REPO)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


def test_an_upward_import_breaks_the_layers(tmp_path):
    """A copy of the package with params importing the CLI fails the contract."""
    shutil.copytree(REPO / "baxter_jax", tmp_path / "baxter_jax")
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    params = tmp_path / "baxter_jax" / "params.py"
    params.write_text(params.read_text() + "\nimport baxter_jax.cli.app  # planted\n")
    out = _lint(tmp_path, pythonpath=tmp_path)
    assert out.returncode != 0, out.stdout
    assert "BROKEN" in out.stdout and "baxter_jax.params -> baxter_jax.cli.app" in out.stdout


def test_import_baxter_jax_loads_no_cli():
    code = "import sys, baxter_jax; print(sorted(m for m in sys.modules if m.startswith('baxter_jax.cli')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_argparse_only_in_the_cli():
    offenders = [
        str(p.relative_to(REPO))
        for p in (REPO / "baxter_jax").rglob("*.py")
        if "cli" not in p.relative_to(REPO / "baxter_jax").parts
        and any(
            line.startswith(("import argparse", "from argparse"))
            for line in p.read_text().splitlines()
        )
    ]
    assert offenders == []


def test_nothing_cites_documents_users_do_not_get():
    """Users get docs/, never the project's internal specification."""
    roots = ["baxter_jax", "docs", "tests", "benchmarks", "experiments", "README.md"]
    files = [p for r in roots for p in ([REPO / r] if r.endswith(".md") else (REPO / r).rglob("*"))]
    bad = []
    for p in files:
        if p.suffix not in (".py", ".md", ".toml") or p == Path(__file__):
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if INTERNAL_CITATION.search(line):
                bad.append(f"{p.relative_to(REPO)}:{i}")
    assert bad == []


@pytest.mark.slow
def test_the_wheel_ships_the_model(tmp_path):
    """pip wheel, install into a bare target, load the MJCF from the installed package."""
    wheels, site = tmp_path / "wheels", tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(REPO)],
        check=True,
    )
    (wheel,) = wheels.glob("baxter_jax-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        shipped = set(zf.namelist())
    sources = {str(p.relative_to(REPO)) for p in (REPO / "baxter_jax").rglob("*.py")}
    assert sources <= shipped, f"modules missing from the wheel: {sorted(sources - shipped)}"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--target",
            str(site),
            str(wheel),
        ],
        check=True,
    )
    code = (
        "import mujoco; from baxter_jax.physics.model import ASSET_PATH; "
        "m = mujoco.MjModel.from_xml_path(ASSET_PATH); print(ASSET_PATH, m.nq)"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    path, nq = out.stdout.split()
    assert Path(path).is_relative_to(site) and nq == "7"
