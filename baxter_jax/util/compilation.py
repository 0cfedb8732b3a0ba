"""Count XLA compilations and their time, from JAX's own monitoring events.

One counter for every place that asks "did this compile again?": the compile-once test of the
move API, stage summaries. A persistent-cache hit compiles nothing and is not counted.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator

from jax import monitoring

BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@dataclasses.dataclass
class Compilations:
    """Backend compilations seen so far: how many, and their total duration (s)."""

    count: int = 0
    seconds: float = 0.0


@contextlib.contextmanager
def count_compilations() -> Iterator[Compilations]:
    """Count the XLA backend compilations of the enclosed block (any thread of this process)."""
    seen = Compilations()

    def listener(event: str, duration_s: float, **_: object) -> None:
        if event == BACKEND_COMPILE_EVENT:
            seen.count += 1
            seen.seconds += duration_s

    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(listener)
