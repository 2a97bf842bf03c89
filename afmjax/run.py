"""The static settings of a run: `make_run` checks them against the parameters and builds a `Run`.

A `Run` is hashable and holds only static choices (step, length, window, mode, observation,
noise sources): `simulate` compiles one program per distinct `Run`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .contact import MIN_CONTACT_STEPS
from .errors import ParameterError
from .loop import LoopSpec
from .params import Params

__all__ = [
    "Run",
    "make_run",
    "trace_records",
    "MODES",
    "IMPACTS",
    "STARTS",
    "OBSERVE",
    "NOISE",
    "MAX_STEPS",
    "MAX_OMEGA_DT",
]

MAX_STEPS = 2**31 - 1  # the step counter is int32
MODES = ("exact", "smooth")
IMPACTS = ("reset", "none")
STARTS = ("rest", "free", "thermal")
OBSERVE = ("full", "loop", "tones", "image")
NOISE = ("thermal", "detector")
MAX_OMEGA_DT = 0.1  # >= 63 steps per period of the fastest mode or tone


@dataclasses.dataclass(frozen=True)
class Run:
    """Static run settings (hashable: a new value compiles a new scan).

    ``dt`` [s]; ``n_steps``; ``window_start``: first step of the observation window (whole
    periods of the lowest tone); ``tone_window_start``: per tone, the first step of the longest
    whole number of that tone's periods inside the window; ``record_every``: steps per trace row;
    ``chunk``: steps per checkpointed chunk (a multiple of ``record_every``); ``observe``:
    which window reductions the run keeps (`OBSERVE`, see `make_run`); ``progress``: report the
    steps done to the bar of `tracking` after each chunk (a host callback, for the command line;
    ``observe='full'`` runs only); ``noise``: the random sources compiled in (`NOISE`; a run with
    any needs a key); ``viscous``: the viscous contact force is compiled in; ``batched``: the
    run will be vmapped, so its step loop carries each state slot as a buffer of its own (see
    `make_run`); ``noise_hold``: steps each random draw is held over (`choose_noise_hold`).
    """

    dt: float
    n_steps: int
    window_start: int
    tone_window_start: tuple
    record_every: int
    mode: str = "exact"
    impact: str = "reset"
    start: str = "rest"
    x64: bool = False
    max_impacts: int = 256
    unroll: int = 1
    chunk: int = 256
    loop: LoopSpec | None = None
    observe: str = "full"
    progress: bool = False
    noise: tuple = ()
    viscous: bool = False
    batched: bool = False
    noise_hold: int = 1

    @property
    def dtype(self):
        return jnp.float64 if self.x64 else jnp.float32


def make_run(
    params: Params,
    *,
    dt: float,
    periods: float,
    window: float = 20.0,
    mode: str = "exact",
    impact: str = "reset",
    start: str = "rest",
    x64: bool = False,
    records: int = 4000,
    max_impacts: int = 256,
    unroll: int = 1,
    chunk: int = 256,
    loop: LoopSpec | None = None,
    observe: str = "full",
    progress: bool = False,
    noise: tuple | None = None,
    viscous: bool | None = None,
    batched: bool = False,
    noise_hold: int | None = None,
) -> Run:
    """Validate the run settings against ``params`` and build a `Run`.

    Args:
        params: the parameters the run is checked against (its step against their fastest
            mode, its smooth contact against ``contact_time``; the noise and viscous defaults).
        dt: time step [s].
        periods: run length, in periods of the lowest drive tone.
        window: observation window at the end of the run, in the same periods.
        mode: 'exact' (impact law) or 'smooth' (penalty contact, differentiable).
        impact: 'reset' (impact law) or 'none' (forces only).
        start: 'rest', 'free' (the linear steady state) or 'thermal' (equilibrium draws).
        x64: integrate in float64 (needs ``jax_enable_x64``).
        records: about how many trace rows to keep (at least one per chunk).
        max_impacts: how many first impacts to keep.
        unroll: of the step loop (more than 1 splits the loop body into separately
            dispatched kernels, slower on CPU).
        chunk: steps per checkpointed chunk (reverse-mode memory grows with chunks, not steps).
        loop: the feedback loop's static choices (`afmjax.LoopSpec`), None for a fixed base.
        observe: 'full' (every window reduction, the first impacts, the trace's harmonics) or
            'loop' (a closed-loop run's metrics only, accumulated inside the step loop: the
            loop sums, the step count, impacts and peak force; the rest NaN / empty). 'loop' is
            what tuning reads, several times faster batched; or 'tones' (the tip deflection's
            first harmonic at each tone over the window, `afmjax.tone_lockin`, and the step
            count only: an APD sweep's, at about the step's own cost); or 'image' ('loop' and
            each trace record's tone harmonics, summed in the step loop: what an image reads).
        progress: report the steps done to the bar of `afmjax.progress.tracking`.
        noise: the random sources to compile, from `NOISE` ('thermal', 'detector'); None:
            those that ``params`` switch on. A source not compiled is off whatever the
            parameters passed to `simulate` later (to vmap over temperature from 0, name it).
        viscous: compile the viscous contact force (None: if ``params.eta`` > 0; a run
            compiled without it ignores eta, and the elastic step stays exactly the elastic one).
        batched: the run is meant for `vmap` over many trajectories: the step loop carries each
            state slot as a vector of its own over the batch (faster batched, slower for one
            trajectory). The numbers agree bit for bit with ``observe='loop'``, to float32
            rounding with 'full'.
        noise_hold: steps each thermal and detector draw is held over, a divisor of the
            trace's rows (None: `choose_noise_hold`'s choice for ``params``; 1: a draw every step).

    Returns:
        The `Run` (hashable: a new one compiles a new scan).

    Raises:
        ParameterError: a setting out of range, named.
    """
    if viscous is None:
        viscous = bool(np.any(np.asarray(params.eta) > 0))
    if noise is None:  # the detector's noise only matters to what reads the deflection: a loop, Q-control
        reads = loop is not None or isinstance(params.q_gain, jax.core.Tracer) or np.any(np.asarray(params.q_gain) != 0)
        on = {
            "thermal": np.any(np.asarray(params.temperature) > 0),
            "detector": reads and np.any(np.asarray(params.detector_noise) > 0),
        }
        noise = tuple(name for name in NOISE if on[name])
    noise = tuple(noise)
    for name in noise:
        if name not in NOISE:
            raise ParameterError("noise", name, f"from {', '.join(NOISE)}")
    for name, val, allowed in (
        ("mode", mode, MODES),
        ("impact", impact, IMPACTS),
        ("start", start, STARTS),
        ("observe", observe, OBSERVE),
    ):
        if val not in allowed:
            raise ParameterError(name, val, f"one of {', '.join(allowed)}")
    if observe in ("loop", "image") and loop is None:
        raise ParameterError("observe", observe, "'full' for a run without a feedback loop (loop=None)")
    if not (np.isfinite(dt) and dt > 0):
        raise ParameterError("dt", dt, "a finite time step > 0 s")
    if not (np.isfinite(periods) and periods > 0):
        raise ParameterError("periods", periods, "a run length > 0 periods")
    if not (np.isfinite(window) and 0 < window <= periods):
        raise ParameterError("window", window, f"between 0 and the run length ({periods} periods)")
    if int(records) < 1:
        raise ParameterError("records", records, "at least 1")
    omega_max = 2 * math.pi * max(np.max(params.f), np.max(params.drive_frequency))
    if omega_max * dt > MAX_OMEGA_DT:
        raise ParameterError(
            "dt", dt, f"must be <= {MAX_OMEGA_DT / omega_max:.4g} s (omega dt <= {MAX_OMEGA_DT} for the fastest mode)"
        )
    if mode == "smooth" and impact == "reset" and params.contact_time < MIN_CONTACT_STEPS * dt:
        raise ParameterError(
            "dt",
            dt,
            f"must be <= contact_time/{MIN_CONTACT_STEPS} = {params.contact_time / MIN_CONTACT_STEPS:.4g} s "
            "so that the smooth contact is resolved",
        )
    f_low = float(np.min(params.drive_frequency))
    n_steps = int(round(periods / f_low / dt))
    # chunks of `chunk` steps hold a whole number of trace rows (at least one)
    chunk = max(1, min(int(chunk), n_steps))
    rows = max(1, chunk // max(1, n_steps // int(records)))
    record_every = chunk // rows
    chunk = rows * record_every
    n_window = max(1, int(round(window / f_low / dt)))
    if n_steps < 1:
        raise ParameterError("periods", periods, "a run of at least one step")
    if n_steps > MAX_STEPS:
        raise ParameterError(
            "periods",
            periods,
            f"at most {MAX_STEPS * dt * f_low:.4g} periods at dt = {dt:.3g} s "
            f"(the step counter holds {MAX_STEPS} steps)",
        )
    tone_start = []
    for fk in np.asarray(params.drive_frequency, dtype=float):
        whole = max(1, math.floor(window * fk / f_low + 1e-9))
        tone_start.append(n_steps - min(n_steps, int(round(whole / fk / dt))))
    f_max = omega_max / (2 * math.pi)
    if noise_hold is None:
        noise_hold = choose_noise_hold(f_max, dt, record_every)
    elif not (isinstance(noise_hold, int | np.integer) and noise_hold >= 1 and record_every % noise_hold == 0):
        raise ParameterError(
            "noise_hold", noise_hold, f"a whole number of steps >= 1 that divides the {record_every} steps of a record"
        )
    return Run(
        dt=float(dt),
        n_steps=n_steps,
        window_start=n_steps - min(n_window, n_steps),
        tone_window_start=tuple(tone_start),
        record_every=record_every,
        mode=mode,
        impact=impact,
        start=start,
        x64=bool(x64),
        max_impacts=int(max_impacts),
        unroll=int(unroll),
        chunk=chunk,
        loop=loop,
        observe=observe,
        progress=bool(progress),
        noise=tuple(name for name in NOISE if name in noise),
        viscous=bool(viscous),
        batched=bool(batched),
        noise_hold=int(noise_hold),
    )


# The thermal force and the detector noise are drawn every `noise_hold` steps and held (a
# zero-order hold, each draw of variance 1/hold so that the density stays the same): their
# density then falls off as sinc^2(pi f h), h the hold, which must cost under HOLD_LOSS at the
# fastest mode or tone. A random draw costs ~40 ns on a CPU core, more than the rest of a loop
# step, and a detector or thermal force white beyond ~10 MHz matters to nothing the loop reads.
HOLD_LOSS = 1e-3


def choose_noise_hold(f_max: float, dt: float, record_every: int) -> int:
    """Steps to hold each random draw: the longest hold h = n ``dt``, n a divisor of
    ``record_every``, whose density loss at ``f_max`` [Hz], 1 - sinc^2(pi f h) ~ (pi f h)^2 / 3,
    stays under `HOLD_LOSS`."""
    longest = math.sqrt(3.0 * HOLD_LOSS) / (math.pi * f_max)
    n = max(1, int(longest / dt))
    return max(d for d in range(1, min(n, record_every) + 1) if record_every % d == 0)


def trace_records(periods: float, n_steps: int) -> int:
    """How many trace rows a run of ``periods`` and ``n_steps`` keeps by default on the command
    line: every step of a short run, else ~40 per period, at least 4000 and at most 20000 (a
    plot's resolution without memory growing with the run)."""
    return int(min(max(n_steps, 1), max(4000, 40 * periods), 20000))
