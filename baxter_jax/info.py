"""Provenance recorded next to every result: versions, device, date, command."""

from __future__ import annotations

import datetime
import platform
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


def run_info() -> dict[str, object]:
    """Versions, device, UTC date and the command line."""
    return {
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        "versions": versions(),
        "device": device(),
    }
