"""Results files and folders: atomic writes, strict JSON, and the one results-folder discipline.

Writes go to ``NAME.tmp`` in the same folder, are fsynced, renamed over ``NAME`` and the folder is
fsynced: a reader (or a resume after a kill) sees the old file or the whole new one. Every file
is mode 0644 (:data:`FILE_MODE`). JSON is strict: NaN and +-inf are written as ``null`` (the one
encoding of a non-finite number; a reader that needs +inf back, such as a history's best value
before any finite evaluation, maps ``null`` to it).

Every command that writes a results folder claims it with :func:`claim_results_dir`: a new (or
empty) folder, or, to resume, one that holds a run of the same kind; anything else is refused
before any work, naming the folder. The claim holds a lock (``.lock``, an ``flock``) until the
process ends or the claim is released, so two processes never work in one folder, and removes the
``*.tmp`` files a killed writer left.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Self

FILE_MODE = 0o644
LOCK_NAME = ".lock"
TMP_SUFFIX = ".tmp"
# What marks a resumable run of each kind: its key file and a field that file's object must hold.
RUN_FILES = {
    "optimize": ("config.json", "run"),
    "experiment": ("results.json", "config"),
    "learn": ("config.json", "config"),
}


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


def dumps_strict(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of obj with non-finite floats as null (never NaN/Infinity tokens)."""
    return json.dumps(finite_or_none(obj), allow_nan=False, **kwargs)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one."""
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)  # the same mode whatever the umask or an earlier file's
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return path


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | os.PathLike[str], obj: Any, *, indent: int = 1) -> Path:
    """Write ``obj`` as strict JSON (non-finite floats become null), atomically."""
    return write_text_atomic(path, dumps_strict(obj, indent=indent) + "\n")


def write_figure_atomic(fig: Any, path: str | os.PathLike[str], **savefig: Any) -> Path:
    """``fig.savefig`` (a Matplotlib figure) into ``path`` atomically; the suffix names the format."""
    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=path.suffix.lstrip(".") or "png", **savefig)
    return write_bytes_atomic(path, buffer.getvalue())


def read_json(path: str | os.PathLike[str], kind: type = dict) -> Any:
    """The JSON value in ``path``, which must be a ``kind``; ``ValueError`` naming the file if not."""
    path = Path(path)
    try:
        value = json.loads(path.read_text())
    except OSError as err:
        raise ValueError(f"cannot read {path}: {err.strerror or err}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is corrupt (not JSON: {err}); restore or remove it") from None
    if not isinstance(value, kind):
        raise ValueError(  # noqa: TRY004 (a corrupt file: the CLI reports ValueErrors)
            f"{path} is corrupt: expected a JSON {'object' if kind is dict else kind.__name__}, "
            f"got {type(value).__name__}"
        )
    return value


def holds_run(path: str | os.PathLike[str], kind: str) -> bool:
    """Whether folder ``path`` holds a run of ``kind`` ('optimize', 'experiment') to resume."""
    name, _ = RUN_FILES[kind]
    return (Path(path) / name).is_file()


def read_run(path: str | os.PathLike[str], kind: str) -> dict[str, Any]:
    """The key file of the run of ``kind`` in folder ``path``, checked; ``ValueError`` if none."""
    name, field = RUN_FILES[kind]
    file = Path(path) / name
    if not file.is_file():
        raise ValueError(f"cannot resume: {path} holds no run (no {name})")
    value = read_json(file)
    if not isinstance(value.get(field), dict):
        raise ValueError(f"{file} is corrupt: its {field!r} is not a JSON object")  # noqa: TRY004
    return value


class ResultsDir:
    """A claimed results folder: ``path`` and the lock held on it (released by :meth:`release`)."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self._fd = path, fd

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = -1

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _lock(path: Path) -> int:
    lock = path / LOCK_NAME
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, FILE_MODE)
    except OSError as err:
        raise ValueError(f"--out {path} cannot be written: {err.strerror or err}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        if err.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise ValueError(
                f"{path} is in use by another process (pid {holder}); wait for it to finish "
                "or choose another folder"
            ) from None
        raise ValueError(f"cannot lock {lock}: {err.strerror or err}") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _remove_stray_tmp(path: Path) -> None:
    for tmp in path.rglob(f"*{TMP_SUFFIX}"):
        if tmp.is_file():
            tmp.unlink()


def claim_results_dir(
    path: str | os.PathLike[str], kind: str | None = None, *, resume: bool = False
) -> ResultsDir:
    """Claim a results folder before any work: new or empty, or (``resume``) a run of ``kind``.

    ``kind`` names the resumable run a folder may hold ('optimize', 'experiment'; None for
    commands that only write new folders). Raises ``ValueError`` naming the folder when it is a
    file, holds other files, cannot be created or written, holds no run of ``kind`` to resume, or
    is locked by another process. Stray ``*.tmp`` files of a killed writer are removed.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"--out {path} is a file, not a folder")
    if resume:
        if kind is None or not path.is_dir():
            raise ValueError(f"cannot resume: {path} holds no run")
        read_run(path, kind)
    elif path.is_dir():
        # the lock and a killed writer's temp files do not count (the temp files are removed)
        held = sorted(
            p.name
            for p in path.iterdir()
            if p.name != LOCK_NAME and not p.name.endswith(TMP_SUFFIX)
        )
        if held and kind is not None and holds_run(path, kind):
            raise ValueError(
                f"{path} already holds a run; continue it with --resume {path} "
                "or choose another --out folder"
            )
        if held:
            shown = ", ".join(held[:4]) + (", ..." if len(held) > 4 else "")
            raise ValueError(f"--out {path} already holds files ({shown}); choose a new folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {path} cannot be written: {err.strerror or err}") from None
    claim = ResultsDir(path, _lock(path))
    _remove_stray_tmp(path)
    return claim


def new_results_dir(path: str | os.PathLike[str]) -> ResultsDir:
    """Claim a new results folder (one that holds nothing yet) before any work is done."""
    return claim_results_dir(path)


def optional_new_results_dir(
    path: str | os.PathLike[str] | None,
) -> contextlib.AbstractContextManager[ResultsDir | None]:
    """:func:`new_results_dir` as a ``with`` block that releases the lock; nothing for None."""
    return contextlib.nullcontext() if path is None else new_results_dir(path)
