"""What a run returns: `Result`, its decimated `Trace`, and the window sums by name (`Result.window`).

Everything here is in the scan's internal units (nm, us, 1e-12 kg; forces nN, energies aJ):
`afmjax.observables` turns it into SI-named values.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .model import Model
from .reductions import Acc, Window

__all__ = ["Result", "Trace", "empty_trace", "join_traces"]


class Trace(NamedTuple):
    """One row per record of ``Run.record_every`` steps (internal units; a vmapped run adds a
    leading batch axis to each field). At each record's end: ``deflection`` the tip deflection z
    [nm], ``sample`` the sample height sigma [nm], ``base`` the base height b [nm], ``estimate``
    the feedback loop's amplitude estimate [nm] (0 without a loop); ``impacts`` during the record;
    ``harmonics`` (records, K, 2) per tone the record's Hann-tapered first harmonic of the
    deflection (A cos phi, A sin phi) [nm], NaN when ``observe='loop'`` (read it with
    `afmjax.observables.record_tones`)."""

    deflection: jnp.ndarray
    sample: jnp.ndarray
    impacts: jnp.ndarray
    base: jnp.ndarray
    estimate: jnp.ndarray
    harmonics: jnp.ndarray


def empty_trace(n_tones: int, dtype) -> Trace:
    zero = jnp.zeros((0,), dtype)
    return Trace(zero, zero, zero, zero, zero, jnp.zeros((0, n_tones, 2), dtype))


def join_traces(traces) -> Trace:
    return jax.tree.map(lambda *leaves: jnp.concatenate(leaves), *traces)


class Result(NamedTuple):
    """Raw simulation output (internal units; see `afmjax.observables` for SI).

    ``state`` final packed state; ``acc`` window reductions (layout `afmjax.reductions.Acc`);
    ``impacts`` (M, 3) first M impacts as (step index, crossing fraction of that step, approach
    speed [nm/us]); ``counters`` int32 (steps done, total impacts, first diverged step or -1);
    ``trace`` the decimated record (`Trace`); ``model`` the internal-unit constants used.
    """

    state: jnp.ndarray
    acc: jnp.ndarray
    impacts: jnp.ndarray
    counters: jnp.ndarray
    trace: Trace
    model: Model

    def window(self, n_modes: int, n_tones: int) -> Window:
        """The window reductions by name (`afmjax.reductions.Window`), for a run of ``n_modes``
        modes and ``n_tones`` drive tones; the closed-loop sums are there when the run had a loop."""
        return Acc.of(self.acc, n_modes, n_tones).unpack(self.acc)
