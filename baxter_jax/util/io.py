"""Results files: atomic writes (temp file, fsync, rename) and strict JSON (no NaN or Infinity)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any


def finite_or_none(obj: Any) -> Any:
    """obj with every non-finite float (NaN, +-inf) replaced by None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def mark_non_finite(record: dict[str, Any]) -> dict[str, Any]:
    """:func:`finite_or_none` of a record, plus ``"non_finite_replaced": true`` if it changed
    anything (so a null that stands for NaN or inf is never mistaken for a missing value)."""
    clean = finite_or_none(record)
    if json.dumps(clean) != json.dumps(record):
        clean["non_finite_replaced"] = True
    return clean


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` so that a reader sees the old file or the whole new one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def write_json_atomic(path: str | os.PathLike[str], obj: Any, *, indent: int = 1) -> Path:
    """Write ``obj`` as strict JSON (non-finite floats become null), atomically."""
    text = json.dumps(finite_or_none(obj), indent=indent, allow_nan=False)
    return write_text_atomic(path, text + "\n")


def new_results_dir(path: str | os.PathLike[str]) -> Path:
    """Create a results folder that holds nothing yet, before any work is done.

    Raises ``ValueError`` naming the folder when it already holds files (results are never
    silently overwritten; resumable commands have their own ``--resume``) or cannot be created.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"--out {path} is a file, not a folder")
    if path.is_dir() and any(path.iterdir()):
        raise ValueError(f"--out {path} already holds files; choose a new folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"--out {path} cannot be written: {err.strerror or err}") from None
    return path
