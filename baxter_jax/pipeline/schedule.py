"""The stages of a run side by side: a dependency graph, each stage in a spawned process.

On a GPU the study is bound by latency: tracing Python functions (which holds the GIL), XLA
compiling on one host core, dispatching small programs. Its stages are largely independent
(the optimizations, the sensitivity, the step-size study and the identification need nothing of
each other), so :func:`run_side_by_side` runs every stage whose inputs are ready in a process of
its own, up to ``workers`` at a time, while the calling process stays the only writer of
``results.json``:

- a stage process computes exactly what the stage computes in the calling process (the same
  programs on the same inputs, JAX configured the same way: :func:`jax_settings`), so results
  do not depend on the scheduling;
- its ``run.save()`` sends the results it owns (:data:`OWNS`) to the caller, which merges them
  and rewrites ``results.json``: an interrupted stage resumes from its last save, as before;
- its warnings, compilations and wall time are its own and come back with its results; an error
  comes back as the stage's exception (with the stage's traceback as a note) after the stages
  already running have finished and been saved.

The cheap stages of :data:`INLINE` run in the calling process. ``BAXTER_JAX_WORKERS=1`` runs
every stage there, one after another in :data:`STAGES` order.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import queue as queue_module
import sys
import threading
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["DEPENDS", "INLINE", "OWNS", "PRIORITY", "jax_settings", "run_side_by_side"]

# The stages of a run, in the order one after another runs them.
STAGES = (
    "references",
    "optimize",
    "sensitivity",
    "stepsize",
    "export",
    "experiment",
    "identify",
    "figures",
    "report",
)
# What each stage reads of the others' results (a stage not run counts as ready).
DEPENDS: dict[str, tuple[str, ...]] = {
    "references": (),
    "optimize": (),
    "sensitivity": (),
    "stepsize": (),
    "export": ("optimize",),
    "experiment": ("optimize",),
    "identify": (),
    "figures": ("references", "optimize"),
    "report": STAGES[:-1],
}
# The top-level keys of results.json that each stage writes (and nothing else does).
OWNS: dict[str, tuple[str, ...]] = {
    "references": ("references",),
    "optimize": ("optimize_runs", "optimize"),
    "sensitivity": ("sensitivity",),
    "stepsize": ("stepsize",),
    "export": ("trajectories",),
    "experiment": ("experiment",),
    "identify": ("identify",),
    "figures": ("plots",),
    "report": (),
}
# Seconds, not minutes: not worth a process's start (importing JAX and the library).
INLINE = ("references", "report")
# Which ready stage takes a free process first: the longest first.
PRIORITY = ("optimize", "stepsize", "identify", "experiment", "sensitivity", "figures", "export")

# JAX options a stage process must share with its caller to compute the same programs.
_SETTINGS = (
    "jax_enable_x64",
    "jax_platforms",
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_persistent_cache_min_entry_size_bytes",
    "jax_default_matmul_precision",
)


def jax_settings() -> dict[str, Any]:
    """The calling process's JAX options that decide what a stage computes and caches."""
    import jax

    return {name: getattr(jax.config, name) for name in _SETTINGS}


def owned(results: dict[str, Any], stage: str) -> dict[str, Any]:
    """The part of ``results`` that ``stage`` writes."""
    return {key: results[key] for key in OWNS[stage] if key in results}


class _LineStream:
    """A stream that is not a terminal: progress bars of stages side by side write whole lines
    instead of redrawing one line that another stage's bar shares."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        return self._stream.write(text)

    def flush(self) -> None:
        self._stream.flush()

    def isatty(self) -> bool:
        return False


def _exit_with_parent() -> None:
    """End this process when the one that started it ends: a killed run leaves no stage writing
    into its folder, where a resumed run (which takes the folder's lock anew) would meet it."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the parent has exited
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="baxter-jax-parent-watch").start()


def _stage_process(
    stage: str,
    experiment: Any,
    out: str,
    results: dict[str, Any],
    progress: bool,
    settings: dict[str, Any],
    messages: Any,
) -> None:
    """A stage in a process of its own; everything it reports goes to ``messages``."""
    _exit_with_parent()
    import jax

    for name, value in settings.items():
        if value is not None:
            jax.config.update(name, value)
    from baxter_jax.pipeline import runner

    try:
        run = runner.StageRun(
            experiment,
            Path(out),
            results,
            progress,
            save=lambda: messages.put(("save", stage, pickle.dumps(owned(results, stage)))),
            stream=_LineStream(sys.stderr),
        )
        wall_s, counts, notes = runner.run_stage(run, stage)
        messages.put(("done", stage, (pickle.dumps(owned(results, stage)), wall_s, counts, notes)))
    except BaseException as error:  # noqa: BLE001 - sent to the caller, which raises it
        text = traceback.format_exc()
        try:
            pickle.dumps(error)
        except Exception:  # noqa: BLE001 - an exception that does not pickle goes as text
            error = RuntimeError(f"{type(error).__name__}: {error}")
        messages.put(("error", stage, (error, text)))
        sys.exit(1)


def run_side_by_side(
    todo: Sequence[str],
    *,
    workers: int,
    run_inline: Callable[[str], None],
    start_args: Callable[[str], tuple[Any, ...]],
    on_save: Callable[[str, dict[str, Any]], None],
    on_done: Callable[[str, dict[str, Any], float, dict[str, Any], list[str]], None],
    on_start: Callable[[str], None],
) -> None:
    """Run the stages ``todo`` in dependency order, up to ``workers`` stage processes at a time.

    ``run_inline(stage)`` runs an :data:`INLINE` stage here; ``start_args(stage)`` gives a stage
    process its (experiment, out, results, progress); ``on_save`` and ``on_done`` receive what it
    sends (``on_done(stage, owned, wall_s, counts, notes)``). After a stage fails, no stage
    starts; the running ones finish (and are saved), then the first failure is raised. An
    interrupt stops the stage processes at once; what they saved is kept.
    """
    # a stage process allocates GPU memory as it needs it: one that took JAX's default 75 % at
    # its start would leave the others none
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    context = multiprocessing.get_context("spawn")
    messages = context.Queue()
    settings = jax_settings()
    pending = list(todo)
    running: dict[str, Any] = {}
    silent: set[str] = set()  # processes seen gone with no message yet
    failures: list[tuple[str, BaseException, str]] = []

    def ready(stage: str) -> bool:
        return not any(d in pending or d in running for d in DEPENDS[stage])

    def start_ready() -> str | None:
        """Start every ready process stage a free slot allows; return a ready inline stage."""
        if failures:
            return None
        inline = None
        for stage in sorted(pending, key=lambda s: PRIORITY.index(s) if s in PRIORITY else -1):
            if not ready(stage):
                continue
            if stage in INLINE:
                inline = inline or stage
            elif len(running) < workers:
                pending.remove(stage)
                on_start(stage)
                process = context.Process(
                    target=_stage_process,
                    args=(stage, *start_args(stage), settings, messages),
                    name=f"baxter-jax-{stage}",
                )
                process.start()
                running[stage] = process
        return inline

    def receive(timeout: float) -> None:
        try:
            kind, stage, payload = messages.get(timeout=timeout)
        except queue_module.Empty:
            for stage, process in list(running.items()):
                if process.exitcode is None:
                    continue
                if stage not in silent:  # its last message may still be on its way
                    silent.add(stage)
                    continue
                # gone without a word: killed, or out of memory
                process.join()
                del running[stage]
                failures.append(
                    (
                        stage,
                        RuntimeError(
                            f"the {stage} stage's process exited with code {process.exitcode} "
                            "before it finished"
                        ),
                        "",
                    )
                )
            return
        if kind == "save":  # pickled in the stage's process at once: a snapshot
            on_save(stage, pickle.loads(payload))
        elif kind == "done":
            running.pop(stage).join()
            data, *rest = payload
            on_done(stage, pickle.loads(data), *rest)
        else:
            running.pop(stage).join()
            failures.append((stage, *payload))

    try:
        while pending or running:
            inline = start_ready()
            if inline is not None:
                pending.remove(inline)
                try:
                    run_inline(inline)
                except Exception as error:  # noqa: BLE001 - raised once the others have finished
                    failures.append((inline, error, ""))
                continue
            if not running:
                break  # after a failure: nothing more starts
            receive(timeout=0.5)
    except BaseException:
        for process in running.values():
            process.terminate()
        for process in running.values():
            process.join()
        raise
    finally:
        messages.close()
    if failures:
        stage, error, text = failures[0]
        if text:
            error.add_note(f"in the {stage} stage's process:\n{text.rstrip()}")
        raise error
