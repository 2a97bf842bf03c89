"""Engaging the loop: the closed-loop state settled at its set-point, as an instrument starts a scan.

An AFM approaches the sample with the loop on and starts scanning once the amplitude holds at
the set-point. `engage` does the same: it runs the loop from the steady free oscillation over a
flat, with a gentle integral gain (the tuning runs' 5e3 /s) when the controller has an integral
term, and returns the final state moved onto the sample height under the tip at the start.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from . import surfaces as surf
from . import units
from .controllers import FORMS
from .errors import ParameterError
from .loop import Control, LoopSpec
from .params import Params
from .run import Run, make_run
from .simulation import simulate, translate_state

__all__ = [
    "engage",
    "engaged_state",
    "simulate_engaged",
    "engaging_run",
    "moved_to",
    "start_height",
    "GENTLE_KI",
    "ENGAGE_PERIODS",
]

GENTLE_KI = 5e3  # [1/s]: settles the default cantilevers within a few hundred periods, no overshoot
ENGAGE_PERIODS = 800.0  # the tuning problem's engaging run


def engaging_run(
    params: Params,
    spec: LoopSpec,
    *,
    dt: float,
    periods: float = ENGAGE_PERIODS,
    mode: str = "exact",
    impact: str = "reset",
    x64: bool = False,
    progress: bool = False,
    batched: bool = False,
):
    """The `Run` that `engage` runs: from the free oscillation, ``periods`` of the lowest drive
    tone, one record. Built from concrete ``params``; the same run serves any params that share
    their frequencies and switches (Q-control's gain and drive, say, traced). ``batched``: laid
    out for `vmap` and observed as a loop (only the final state is read), several times faster
    when many instruments engage at once; its states differ from the packed run's by float32
    rounding, which hundreds of impacting periods amplify to a visible fraction of a picometre."""
    return make_run(
        params,
        dt=dt,
        periods=max(float(periods), 1.0),
        window=1.0,
        mode=mode,
        impact=impact,
        start="free",
        loop=spec,
        records=1,
        x64=x64,
        progress=progress,
        observe="loop" if batched else "full",
        batched=batched,
    )


def engage(
    params: Params,
    control: Control,
    spec: LoopSpec,
    *,
    dt: float,
    height: float = 0.0,
    periods: float = ENGAGE_PERIODS,
    mode: str = "exact",
    impact: str = "reset",
    x64: bool = False,
    progress: bool = False,
    run: Run | None = None,
) -> jax.Array:
    """The engaged state (internal units) of a closed-loop run whose sample starts at ``height``.

    The loop runs from the steady free oscillation over a flat at 0 with a gentle integral gain
    (`GENTLE_KI`, when the controller has an integral term); the settled state is moved onto
    the sample height. The controller's offset b0 is ``params.base`` (its integral is kept
    relative to it) and engaging starts from it; the settled state does not depend on that start.

    Args:
        params: the run's own parameters (SI).
        control: the loop's numeric settings.
        spec: the loop's static choices.
        dt: time step [s].
        height: the sample height under the tip at the start [m]; a sequence gives one state per
            height, stacked.
        periods: length of the engaging run, in periods of the lowest drive tone.
        mode: 'exact' or 'smooth'.
        impact: 'reset' or 'none'.
        x64: float64.
        progress: as `make_run`'s.
        run: an `engaging_run` built beforehand (then ``dt``, ``periods``, ``mode``,
            ``impact``, ``x64`` and ``progress`` are its own), which lets ``params`` be traced:
            engaging inside an objective of Q-control's gain, say.

    Returns:
        The packed state to pass as ``simulate(..., initial=...)`` with a run of the same
            ``spec``, ``mode`` and ``x64``.
    """
    warm_control = control
    if "ki" in FORMS[spec.form]:
        warm_control = dataclasses.replace(
            control, kp=0.0, ki=GENTLE_KI, kii=0.0, kd=0.0, kp2=0.0, ki2=GENTLE_KI, kii2=0.0, kd2=0.0
        )
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((params, control)))
    if run is None:
        run = engaging_run(params, spec, dt=dt, periods=periods, mode=mode, impact=impact, x64=x64, progress=progress)
    # a traced run cannot raise on divergence here: its caller reads the state it gets
    warm = simulate(params, surf.flat(0.0), run, control=warm_control, throw=not traced)
    return moved_to(warm.state, params, run, height)


def engaged_state(params: Params, control: Control, surface: surf.Surface, run):
    """The engaged start of the closed-loop ``run`` over ``surface``: `engage` with the run's own
    step, contact mode, precision, progress reporting and loop (``run.loop``), moved onto the
    sample height under the tip at the start. Pass it as ``simulate(..., initial=...)``."""
    if run.loop is None:
        raise ParameterError("run", run.loop, "a run with a feedback loop (make_run(..., loop=spec))")
    return engage(
        params,
        control,
        run.loop,
        dt=run.dt,
        height=start_height(surface),
        mode=run.mode,
        impact=run.impact,
        x64=run.x64,
        progress=run.progress,
    )


def simulate_engaged(params: Params, surface: surf.Surface, run, control: Control, *, key=None):
    """`afmjax.simulate` of the closed-loop ``run`` from its engaged state (`engaged_state`), as
    an instrument engages before it scans: what ``afmjax simulate --start engaged`` runs."""
    return simulate(
        params, surface, run, initial=engaged_state(params, control, surface, run), control=control, key=key
    )


def moved_to(state, params: Params, run, height):
    """``state``, engaged over a flat at 0, moved onto the sample height ``height`` [m] (a float:
    one state; a sequence: one per height, stacked): the one engage-and-translate step that
    tuning and imaging share."""
    if np.ndim(height) == 0:
        return translate_state(state, params, run, float(height) / units.LENGTH)
    return jax.vmap(lambda h: translate_state(state, params, run, h / units.LENGTH))(np.asarray(height))


def start_height(surface: surf.Surface) -> float:
    """The sample height [m] under the tip at the start of ``surface``'s scan."""
    return float(np.asarray(surf.height(surface, surface.x_start)))
