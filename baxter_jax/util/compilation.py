"""Count XLA compilations and their time, from JAX's own monitoring events.

One counter for every place that asks "did this compile again?": the compile-once test of the
move API, the stage summaries of ``reproduce``, the benchmarks.

JAX reports every program it hands to the backend with one ``backend_compile_duration`` event,
whether XLA compiled it or the persistent compilation cache supplied it; a cache hit is
announced just before, on the same thread, by a ``cache_hits`` event. So a hit is told apart
from a compilation: ``count`` and ``seconds`` are real XLA compilations only, ``cache_hits``
and ``cache_hit_seconds`` the programs read from the cache (and the time that took), and
``trace_seconds`` the time spent tracing Python functions to jaxprs and lowering them to
MLIR (paid on every miss of JAX's in-memory caches, even when XLA compiles nothing).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from collections.abc import Iterator
from typing import Any

from jax import monitoring

BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
TRACE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
)

__all__ = ["Compilations", "count_compilations"]


@dataclasses.dataclass
class Compilations:
    """What the enclosed block compiled: XLA compilations, persistent-cache hits, tracing."""

    count: int = 0
    seconds: float = 0.0
    cache_hits: int = 0
    cache_hit_seconds: float = 0.0
    trace_seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """The counts and times (s) as a JSON-ready dict (results.json, benchmark records)."""
        return {
            "compilations": self.count,
            "compile_s": round(self.seconds, 4),
            "cache_hits": self.cache_hits,
            "cache_hit_s": round(self.cache_hit_seconds, 4),
            "trace_s": round(self.trace_seconds, 4),
        }

    @classmethod
    def from_dict(cls, counts: dict[str, Any]) -> Compilations:
        """The inverse of :meth:`as_dict` (counts sent from another process)."""
        return cls(
            count=int(counts["compilations"]),
            seconds=float(counts["compile_s"]),
            cache_hits=int(counts["cache_hits"]),
            cache_hit_seconds=float(counts["cache_hit_s"]),
            trace_seconds=float(counts["trace_s"]),
        )

    def summary(self) -> str:
        """One line for a stage summary, e.g. ``12 compilations (8.1 s), 3 cache hits``."""
        text = f"{self.count} compilation{'s' * (self.count != 1)} ({self.seconds:.1f} s)"
        if self.cache_hits:
            text += f", {self.cache_hits} cache hit{'s' * (self.cache_hits != 1)}"
        return text


@contextlib.contextmanager
def count_compilations() -> Iterator[Compilations]:
    """Count what the enclosed block compiles (any thread of this process); see the module."""
    seen = Compilations()
    lock = threading.Lock()
    pending_hit: set[int] = set()  # threads whose next backend event is a cache hit

    def on_event(event: str, **_: object) -> None:
        if event == CACHE_HIT_EVENT:
            with lock:
                pending_hit.add(threading.get_ident())

    def on_duration(event: str, duration_s: float, **_: object) -> None:
        with lock:
            if event == BACKEND_COMPILE_EVENT:
                thread = threading.get_ident()
                if thread in pending_hit:
                    pending_hit.discard(thread)
                    seen.cache_hits += 1
                    seen.cache_hit_seconds += duration_s
                else:
                    seen.count += 1
                    seen.seconds += duration_s
            elif event in TRACE_EVENTS:
                seen.trace_seconds += duration_s

    monitoring.register_event_listener(on_event)
    monitoring.register_event_duration_secs_listener(on_duration)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(on_duration)
        monitoring.unregister_event_listener(on_event)
