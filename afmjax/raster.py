"""Lines in order, as a microscope scans them: trace, then retrace, the loop's state carried on.

`raster` runs a closed-loop run over each line's trace and then back over its retrace (the same
profile mirrored: the tip moves in -x), every scan starting from the state the previous one
ended in: the cantilever's oscillation, the drive's phase (carried in the state), the
controller's integrals and the detector's memory all continue. Where one line's retrace ends
(x = 0 at y_k) the next trace starts (x = 0 at y_{k+1}): the slow axis's step is the only jump.

With feedforward (``LoopSpec.feedforward``) trace and retrace keep profiles of their own (the
scan direction reverses, so what one learned is the other's mirror image with the opposite lag),
each updated after its scan from its records of the base and the loop's amplitude error
(`afmjax.feedforward.learn`). A new profile starts where the last
scan's command left off: the difference moves into the controller's integral (its output and
its first integral shift together), so the base does not jump between scans, as the hybrid
controller's switch does not (bumpless); a zero profile shifts nothing.

With self-retuning gains (``LoopSpec.adapt``) each scan runs with Kp, Ki and the feedforward
gain scheduled from how much the scan before it changed from the last one in its direction
(`afmjax.adaptation`): the schedule reads the records of the base and the loop's amplitude
estimate only, never the sample, and a change of Kp moves into the integral at the scan's end
(bumpless).

All scans are one `jax.lax.scan` over a stacked pytree of line surfaces, so the raster
compiles one closed-loop run and is differentiable end to end (gains and feedforward settings).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import units
from .adaptation import bumpless_shift, height_estimate, line_change, schedule_weight, scheduled
from .batching import batched_like
from .controllers import PIDState
from .errors import ParameterError
from .feedforward import Profile, learn, line_profile, record_times
from .loop import Control, feedback_slot, loop_size, setpoint_nm
from .params import Params
from .progress import report_steps
from .result import Trace
from .run import Run
from .simulation import simulate
from .surfaces import Surface

__all__ = ["RasterResult", "raster", "retrace_of", "interleaved"]


class RasterResult(NamedTuple):
    """Per scan (leading axis: trace 0, retrace 0, trace 1, ...; internal units as
    `afmjax.Result`): ``trace`` the records, ``acc`` the packed window sums, ``counters``; then
    the ``state`` the last scan ended in and the feedforward ``profiles`` [m] (trace, retrace)
    after the last update (None without feedforward), and per scan the ``profile`` [m] it ran
    with (None without feedforward) and the ``schedule`` it ran with, rows (theta, Kp, Ki [1/s],
    feedforward gain) (None without ``LoopSpec.adapt``)."""

    trace: Trace
    acc: jnp.ndarray
    counters: jnp.ndarray
    state: jnp.ndarray
    profiles: tuple | None
    profile: jnp.ndarray | None
    schedule: jnp.ndarray | None = None


def retrace_of(surface: Surface, duration: float) -> Surface:
    """The retrace of a line scanned for ``duration`` [s]: its profile mirrored about the middle
    of the table (x -> c - x, c = x_first + x_last) and started where the trace ended, so that the
    tip runs back over the same heights (and moduli) in -x. Profile surfaces only."""
    if surface.kind != "profile":
        raise ParameterError("surface", surface.kind, "a profile surface (afmjax.profile) to retrace")
    c = surface.table_x[..., 0] + surface.table_x[..., -1]
    end = surface.x_start + surface.scan_speed * duration
    flip = lambda a: jnp.flip(jnp.asarray(a), axis=-1)  # noqa: E731
    cm = jnp.asarray(c)[..., None]
    return dataclasses.replace(
        surface,
        table_x=cm - flip(surface.table_x),
        table_h=flip(surface.table_h),
        material_x=cm - flip(surface.material_x) if surface.has_material else surface.material_x,
        material_E=flip(surface.material_E) if surface.has_material else surface.material_E,
        x_start=c - end,
    )


def interleaved(lines: Surface, duration: float) -> Surface:
    """(2 N, ...) scans from (N, ...) stacked line surfaces: trace 0, retrace 0, trace 1, ..."""
    back = jax.vmap(lambda s: retrace_of(s, duration))(lines)
    return jax.tree.map(
        lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b, jnp.asarray(a).dtype)], 1).reshape(
            (-1,) + jnp.shape(a)[1:]
        ),
        lines,
        back,
    )


def raster(
    params: Params,
    lines: Surface,
    run: Run,
    initial: jax.Array,
    control: Control,
    *,
    key: jax.Array | None = None,
    retrace: bool = True,
) -> RasterResult:
    """Scan stacked ``lines`` (leading axis: line, profile surfaces) in order with ``run`` (a
    closed-loop run: one scan's length and records), starting from ``initial`` (a packed state,
    e.g. `afmjax.engaged_state`), trace then retrace (``retrace``) for every line.

    Args:
        params: the instrument (SI).
        lines: the lines' trace surfaces, stacked.
        run: one scan's run (`afmjax.make_run` with ``loop=``).
        initial: the state the first trace starts from.
        control: the loop's settings (``ff_gain``, ``ff_lead``, ``ff_bandwidth`` with feedforward).
        key: the random key of a run with noise; scan k draws from ``fold_in(key, k)``.
        retrace: also scan each line back (False: every scan in +x, the state still carried).

    Returns:
        A `RasterResult`.
    """
    if run.loop is None:
        raise ParameterError("run", None, "a closed-loop run (make_run(..., loop=spec))")
    duration = run.n_steps * run.dt
    scans = interleaved(lines, duration) if retrace else lines
    n_scans = jax.tree.leaves(scans)[0].shape[0]
    ways = 2 if retrace else 1
    ff, adapt = run.loop.feedforward, run.loop.adapt
    times = record_times(run)
    if ff and times.size < 2:
        raise ParameterError("run records", times.size, ">= 2 trace records per scan to learn a profile from")
    template = line_profile(run) if ff else None
    setpoint = setpoint_nm(params, control)  # A_r [nm]
    n_state = jnp.shape(initial)[-1]
    fb_index = n_state - loop_size(run.loop) + feedback_slot(run.loop) if ff else None
    i1_index = n_state - loop_size(run.loop) + PIDState._fields.index("i1")  # the output follows it

    def body(carry, xs):
        state, profiles, last_u, theta, heights = carry
        surface, k = xs
        way = k % ways
        ctl = scheduled(control, theta) if adapt else control
        run_key = None if key is None else jax.random.fold_in(key, k)
        profile = None
        if ff:
            values = profiles[way]
            profile = Profile(values, template.start, template.spacing)
            # bumpless: the controller takes over what the new profile's start differs by
            jump = (last_u - values[0]) / units.LENGTH
            state = state.at[fb_index].add(jump.astype(state.dtype)).at[i1_index].add(jump.astype(state.dtype))
        result = simulate(params, surface, run, initial=state, control=ctl, key=run_key, feedforward=profile)
        if run.progress:  # the bar counts the raster's steps; a scan's own reports stay below them
            jax.debug.callback(report_steps, (k + 1) * run.n_steps)
        out = (result.trace, result.acc, result.counters)
        end, nxt, new_theta = result.state, ctl, theta
        if adapt:  # the next scan's gains from what this one measured (b, A: never the sample)
            h = height_estimate(result.trace.base, result.trace.estimate, setpoint).astype(heights.dtype)
            change = line_change(h, heights[way]) * units.LENGTH
            first = k < ways  # nothing to compare with yet: the flat set
            new_theta = jnp.where(first, 0.0, schedule_weight(control, change)).astype(theta.dtype)
            heights = heights.at[way].set(h)
            nxt = scheduled(control, new_theta)
            shift = bumpless_shift(ctl.kp, nxt.kp, setpoint - result.trace.estimate[..., -1])
            end = end.at[..., i1_index].add(jnp.asarray(shift, end.dtype))
        if ff:
            error = (setpoint - result.trace.estimate) * units.LENGTH
            new = learn(profile, result.trace.base * units.LENGTH, nxt, times, error)
            profiles = profiles.at[way].set(new.values.astype(profiles.dtype))
            last_u = values[-1]
            out = out + (values,)
        if adapt:
            out = out + (jnp.stack([jnp.asarray(g, theta.dtype) for g in (theta, ctl.kp, ctl.ki, ctl.ff_gain)]),)
        return (end, profiles, last_u, new_theta, heights), out

    dtype = jnp.asarray(initial).dtype
    points = template.values.shape[0] if ff else 1
    # the learned profiles start batched where the state is (`afmjax.batching`)
    rows = times.size if adapt else 1  # the last height estimate per direction, for the schedule
    zero = jnp.zeros((), dtype)
    zeros = (jnp.zeros((ways, points), dtype), zero, zero, jnp.zeros((ways, rows), dtype))
    carry = (jnp.asarray(initial), *batched_like(zeros, initial))
    (state, profiles, _, _, _), out = jax.lax.scan(body, carry, (scans, jnp.arange(n_scans)))
    return RasterResult(
        out[0],
        out[1],
        out[2],
        state,
        tuple(profiles) if ff else None,
        out[3] if ff else None,
        out[-1] if adapt else None,
    )
