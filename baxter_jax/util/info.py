"""Provenance recorded next to every result: versions, device, date, command."""

from __future__ import annotations

import datetime
import functools
import os
import pathlib
import platform
import subprocess
import sys
from importlib import metadata

import jax


def versions() -> dict[str, str]:
    """Versions of Python and of the packages that determine the numbers."""
    out = {"python": platform.python_version()}
    for name in ("baxter_jax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "scipy", "optax"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def device() -> dict[str, object]:
    """The JAX backend and devices in use."""
    devices = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "device_count": len(devices),
        "processor": platform.processor() or platform.machine(),
        "x64": bool(jax.config.jax_enable_x64),
    }


@functools.cache
def source_revision() -> str:
    """The git commit of the baxter_jax source in use (``+dirty`` with uncommitted changes to
    tracked files), or 'unknown' outside a git checkout (an installed wheel, a copied tree, also
    one copied into an untracked folder of another checkout, whose commit is not this code's).
    ``BAXTER_JAX_SOURCE_REVISION`` names it where git cannot (a run from a `git archive`)."""
    named = os.environ.get("BAXTER_JAX_SOURCE_REVISION", "").strip()
    if named:
        return named
    here = pathlib.Path(__file__).resolve().parent

    def git(*args: str) -> str:
        out = subprocess.run(
            ["git", *args], cwd=here, capture_output=True, text=True, timeout=10, check=True
        )
        return out.stdout.strip()

    try:
        git("ls-files", "--error-unmatch", pathlib.Path(__file__).name)  # the checkout's own file
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def record_name(prefix: str, info: dict[str, object]) -> str:
    """A benchmark record's file name: ``PREFIX-DEVICE-KIND-YYYYMMDDTHHMMSS.json`` (UTC), the
    device kind of ``info`` (:func:`run_info`) lower-cased with dashes."""
    kind = str(info["device"]["device_kind"]).lower().replace(" ", "-")
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S")
    return f"{prefix}-{kind}-{stamp}.json"


def run_info() -> dict[str, object]:
    """Versions, source revision, device, UTC date and the command line."""
    return {
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        "source_revision": source_revision(),
        "versions": versions(),
        "device": device(),
    }
