"""Counting what JAX compiles: how many programs, how long tracing and compiling took, how many
the persistent cache served.

JAX traces and compiles every new program shape once per process (a first call of a tuning
objective spends 20-35 s so on two cores); with the persistent compilation cache on
(`afmjax.cache`, on for the ``afmjax`` command) a later process loads the same program from disk
instead. `counting` reads JAX's own monitoring events, so a benchmark can say what a command
compiled and what it found cached::

    with afmjax.compiles.counting() as c:
        ...
    print(c.compiles, c.compile_s, c.cache_hits)
"""

from __future__ import annotations

import contextlib
import dataclasses

import jax

__all__ = ["Compiles", "counting"]

_COMPILE = "/jax/core/compile/backend_compile_duration"
_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_CACHE_REQUEST = "/jax/compilation_cache/compile_requests_use_cache"


@dataclasses.dataclass
class Compiles:
    """What JAX did while `counting`: ``compiles`` backend compilations (a program loaded from the
    persistent cache counts here too: JAX times the load as its compile) and their seconds
    ``compile_s``, ``traces`` and ``trace_s`` (jaxpr tracing), ``lower_s`` (to MLIR),
    ``cache_requests`` programs looked up in the persistent cache and ``cache_hits`` found there;
    ``programs_compiled`` = compiles not served by the cache."""

    compiles: int = 0
    compile_s: float = 0.0
    traces: int = 0
    trace_s: float = 0.0
    lower_s: float = 0.0
    cache_requests: int = 0
    cache_hits: int = 0

    @property
    def programs_compiled(self) -> int:
        return self.compiles - self.cache_hits

    def as_dict(self) -> dict:
        return dataclasses.asdict(self) | {"programs_compiled": self.programs_compiled}


@contextlib.contextmanager
def counting():
    """A context that counts JAX's compilations inside it (yields a `Compiles`, filled as they
    happen); listeners are removed on exit."""
    c = Compiles()

    def duration(event: str, seconds: float, **_):
        if event == _COMPILE:
            c.compiles += 1
            c.compile_s += seconds
        elif event == _TRACE:
            c.traces += 1
            c.trace_s += seconds
        elif event == _LOWER:
            c.lower_s += seconds

    def event(name: str, **_):
        if name == _CACHE_HIT:
            c.cache_hits += 1
        elif name == _CACHE_REQUEST:
            c.cache_requests += 1

    jax.monitoring.register_event_duration_secs_listener(duration)
    jax.monitoring.register_event_listener(event)
    try:
        yield c
    finally:
        jax.monitoring.unregister_event_duration_listener(duration)
        jax.monitoring.unregister_event_listener(event)
