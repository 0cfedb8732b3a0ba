"""The recorded benchmark results are what the docs cite: each must be readable strict JSON."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
PACKAGE = RESULTS.parents[1] / "baxter_jax"


def _strict(text: str) -> None:
    def no_constant(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    json.loads(text, parse_constant=no_constant)


def test_every_record_is_strict_json():
    records = sorted(RESULTS.rglob("*.json"))
    assert len(records) > 10
    bad = []
    for path in records:
        try:
            _strict(path.read_text())
        except ValueError as error:
            bad.append(f"{path.relative_to(RESULTS)}: {error}")
    assert not bad, "\n".join(bad)


def test_source_revision_is_the_checkouts_own_or_named(tmp_path):
    """A copy of the package in an untracked folder of another checkout does not take that
    checkout's commit; BAXTER_JAX_SOURCE_REVISION names a revision where git cannot."""
    repo = tmp_path / "other"
    repo.mkdir()
    git = lambda *a: subprocess.run(["git", *a], cwd=repo, check=True, capture_output=True)
    git("init", "-q")
    (repo / "tracked.txt").write_text("x\n")
    git("add", "tracked.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    copy = repo / "untracked"
    shutil.copytree(PACKAGE, copy / "baxter_jax", ignore=shutil.ignore_patterns("__pycache__"))
    code = "from baxter_jax.util.info import source_revision; print(source_revision())"

    def revision(**env) -> str:
        out = subprocess.run(
            [sys.executable, "-c", code],
            cwd=copy,
            env={**os.environ, "PYTHONPATH": str(copy), **env},
            check=True,
            capture_output=True,
            text=True,
        )
        return out.stdout.strip()

    assert revision(BAXTER_JAX_SOURCE_REVISION="") == "unknown"
    assert revision(BAXTER_JAX_SOURCE_REVISION="1821d4f") == "1821d4f"
    here = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=PACKAGE, check=True, capture_output=True, text=True
    )
    from baxter_jax.util.info import source_revision

    assert source_revision().split("+")[0] == here.stdout.strip()
