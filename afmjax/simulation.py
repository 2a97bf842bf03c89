"""The simulation: `simulate` runs the scan of a `Run` (`afmjax.run`) and returns a `Result`.

The scan is nested: an outer `lax.scan` over chunks of ``Run.chunk`` steps (each wrapped in
`jax.checkpoint`, so reverse-mode memory grows with the number of chunks, not of steps) and an
inner `lax.scan` over the steps of one chunk that carries and emits only the packed state.
The observables of the chunk's steps are then computed vectorised and folded into running
window reductions, and a decimated trace row is kept every ``Run.record_every`` steps: memory
never grows with the number of steps beyond the trace.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from . import noise
from . import surfaces as surf
from .batching import batched_like
from .errors import ParameterError, SimulationDiverged
from .feedforward import Profile, zero_profile
from .integrator import (
    Layout,
    impact_record,
    initial_state,
    interaction,
    project_onto_surface,
    sample_ahead,
    step_ahead,
)
from .kahan import kahan_add
from .loop import Control, feedforward_at, loop_amplitude, loop_consts, loop_init, loop_shifted_slots, loop_size
from .model import Model, build_model, free_lockin
from .params import Params
from .progress import report_steps
from .reductions import (
    BIG,
    Acc,
    loop_terms,
    record_harmonics,
    record_scale,
    record_taper,
    sample_work,
    step_terms,
    tone_taper,
    weights,
)
from .result import Result, Trace, empty_trace, join_traces
from .run import NOISE, Run

__all__ = ["simulate", "simulate_timed", "check_finite", "check_counters", "translate_state"]

_RUNAWAY_NM = 1e6  # |deflection| beyond 1 mm means the integration blew up


_SMALL_BUFFER = 512  # bytes: XLA's CPU runtime runs a loop body inline when all its buffers are this small


def _steps(one_step, carry, length, unroll, state_bytes, blocked):
    """``length`` steps emitting every state, as a scan over blocks of k steps: a k-step block of
    emitted states fits XLA's small-buffer limit, so the CPU runtime runs the step's kernels
    inline instead of dispatching each as a task (several times faster for a closed-loop step
    under XLA's default options; batched runs have large buffers anyway and lose nothing). Only
    with a loop: the fixed-base step is one kernel already and is slower blocked."""
    k_max = max(1, _SMALL_BUFFER // state_bytes) if blocked else 1
    k = max(d for d in range(1, min(k_max, length) + 1) if length % d == 0)
    if 2 * k < min(k_max, length):  # no divisor near k_max: whole blocks of k_max and a remainder
        k = min(k_max, length)
    if k == 1:
        return jax.lax.scan(one_step, carry, None, length=length, unroll=min(unroll, length))

    def block(c, _):
        return jax.lax.scan(one_step, c, None, length=k, unroll=min(unroll, k))

    # whole blocks, then any remainder step by step (a record of a prime number of steps, one
    # drive period of `tapping` at 8 ns, would otherwise lose the blocking and run ~5x slower)
    whole = (length // k) * k
    carry, ys = jax.lax.scan(block, carry, None, length=length // k)
    ys = jax.tree.map(lambda a: a.reshape(whole, *a.shape[2:]), ys)
    rest = length % k
    if rest:
        carry, tail = jax.lax.scan(one_step, carry, None, length=rest, unroll=min(unroll, rest))
        ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ys, tail)
    return carry, ys


def _scan_held(step, carry, z, xs, length: int, hold: int):
    """``length`` steps of ``step(carry, x, xs_row) -> (carry, y)``: ``x`` one draw of ``z`` (per
    channel, one draw per ``hold`` steps, `afmjax.noise.draws`; None: no noise) held over ``hold``
    steps, ``xs_row`` the step's row of ``xs`` (a pytree of (``length``, ...) arrays, or None).
    A scan over the draws of a scan over each draw's steps. Why: under vmap a scan's rows are
    contiguous over the batch, where a step's own slice of the draws (or of a batched profile)
    would read one strided column (measured ~20 ns a step at 108 trajectories). Emits
    (``length``, ...)."""
    if z is None:
        return jax.lax.scan(lambda c, r: step(c, None, r), carry, xs, length=length)
    full, rest = divmod(length, hold)
    rows = jax.tree.map(lambda a: a[: full * hold].reshape(full, hold, *a.shape[1:]), xs)

    def held(c, draw):
        x, r = draw
        return jax.lax.scan(lambda c2, r2: step(c2, x, r2), c, r, length=hold)

    carry, ys = jax.lax.scan(held, carry, (tuple(a[:full] for a in z), rows), length=full)
    ys = jax.tree.map(lambda a: a.reshape(full * hold, *a.shape[2:]), ys)
    if rest:
        last = tuple(a[full] for a in z)
        tail_xs = jax.tree.map(lambda a: a[full * hold :], xs)
        carry, tail = jax.lax.scan(lambda c, r: step(c, last, r), carry, tail_xs, length=rest)
        ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ys, tail)
    return carry, ys


def _simulate(
    params: Params, surface: surf.Surface, run: Run, initial=None, control=None, key=None, feedforward=None
) -> Result:
    dtype = run.dtype
    model = build_model(params, run.dt, dtype)
    surface = surf.to_internal(surface, dtype)
    controlled = run.loop is not None
    if controlled and control is None:
        raise ParameterError("control", None, "a Control when the run has a feedback loop (Run.loop)")
    layout = Layout(params.n_modes, params.n_tones, loop_size(run.loop) if controlled else 0)
    A = Acc(params.n_modes, params.n_tones, controlled)
    opts = dict(layout=layout, mode=run.mode, impact=run.impact, force_model=params.force_model, viscous=run.viscous)
    if controlled and run.loop.feedforward and feedforward is None:
        feedforward = zero_profile()
    elif feedforward is not None and not (controlled and run.loop.feedforward):
        raise ParameterError("feedforward", "a profile", "a loop with feedforward (make_control(feedforward=True))")
    consts = loop_consts(control, params, dtype, feedforward) if controlled else None
    step_opts = dict(opts, loop=(run.loop, consts) if controlled else None)
    if key is None and (run.start == "thermal" or run.noise):
        raise ParameterError(
            "key",
            None,
            "a random key (simulate(..., key=jax.random.key(seed))) for a run with "
            f"noise {run.noise} or start 'thermal'",
        )
    stream, init_key = noise.split(key) if key is not None else (None, None)
    thermal, detector = "thermal" in run.noise, "detector" in run.noise
    ids = noise.channels(params.n_modes, thermal, detector)

    def step_inputs(steps):
        """What each of ``steps`` reads besides its state, for them all at once outside the step
        loop (vectorised, and read by the steps as contiguous rows, not as the strided columns
        of a batched table): the sample (height, rate) at t_{n+1} (`sample_ahead`) and the
        feedforward profile's value (`afmjax.loop.feedforward_at`, None without feedforward)."""
        ahead = jax.vmap(lambda m: sample_ahead(surface, m, model.dt))(steps)
        if not (controlled and run.loop.feedforward):
            return ahead, None
        return ahead, feedforward_at(run.loop, consts, steps, model.dt)

    def step_noise(n0, length):  # the steps' draws: per channel (length,): N thermal forces, the detector's two
        if not ids:
            return None
        return noise.draws(stream, n0, length, ids, dtype, run.noise_hold)

    def window_terms(sums, extrema, prev, ys, records, n):
        q, ext = jax.vmap(
            lambda a, b, e, k: step_terms(model, surface, a, b, e, k, run, layout, params.force_model, A, consts)
        )(prev, ys, records, n)
        w = jax.vmap(lambda k: weights(k, run, A, dtype))(n)
        sums = sums + jnp.sum(w * q, axis=0)
        inw = (n >= run.window_start)[:, None]
        return sums, jnp.maximum(extrema, jnp.max(jnp.where(inw, ext, -BIG), axis=0))

    def chunk(carry, length, observe=True, first=0, index=None):
        # The step loop carries and emits only the packed state: on XLA's CPU backend a loop body
        # of one or two kernels runs ~15x faster per step than one split into many (each kernel
        # is a separately dispatched task). Impacts and window observables are then recomputed
        # vectorised over the chunk, the observables only for chunks inside the window.
        y, (sums, extrema), ibuf, counters = carry
        # the chunk's first step ``first`` is the same for every trajectory of a vmapped batch
        # (unbatched), so that the steps' look-ups by it (their noise) are slices, not gathers; the
        # step counter has the scan's own index type (int64 under jax_enable_x64), so that XLA
        # merges the two increments: a second, independent one makes the CPU runtime dispatch
        # the loop body's kernels concurrently, ~15x slower
        n0 = jnp.asarray(first).astype(jax.dtypes.canonicalize_dtype(np.int64))  # int32 unless x64
        z = step_noise(n0, length)
        steps = n0 + jnp.arange(length, dtype=n0.dtype)
        rows = step_inputs(steps)

        def held_step(carry, x, row):
            y, n = carry
            ahead, ff = row
            y, _ = step_ahead(
                model, surface, y, n, ahead, **step_opts, noise=_parts(x, thermal, detector), feedforward=ff
            )
            return (y, n + 1), y

        if run.batched:  # each slot a buffer of its own (see `step_ahead`), stacked once per chunk
            (y_end, _), ys = _scan_held(held_step, (tuple(y), n0), z, rows, length, run.noise_hold)
            y_end, ys = jnp.stack(y_end), jnp.stack(ys, axis=1)
        else:  # one trajectory: its draws and inputs are contiguous, a step reads its own by index

            def one_step(carry, _):
                local = carry[1] - n0
                x = None if z is None else noise.at_step(z, local, run.noise_hold)
                row = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, local, keepdims=False), rows)
                return held_step(carry, x, row)

            (y_end, _), ys = _steps(one_step, (y, n0), length, run.unroll, y.size * y.dtype.itemsize, controlled)
        n = steps.astype(jnp.int32)
        xs = None if z is None else noise.per_step(z, length, run.noise_hold)
        prev = jnp.concatenate([y[None], ys[:-1]])
        if xs is None:
            all_records = jax.vmap(lambda a, k: impact_record(model, surface, a, k, **opts))
            rec_args = (prev, n)
        else:
            all_records = jax.vmap(
                lambda a, k, x: impact_record(model, surface, a, k, noise=_parts(x, thermal, detector), **opts)
            )
            rec_args = (prev, n, xs)
        if observe or run.mode != "exact" or run.impact != "reset":
            records = all_records(*rec_args)
        else:
            # a chunk whose tip stays further from the sample than it can move in one step cannot
            # hold an impact: skip recomputing its records (most chunks of a tapping run)
            b = prev[:, layout.loop.start] if layout.n_loop else model.base
            gap = b + jnp.sum(prev[:, layout.z], axis=1) - prev[:, layout.sigma]
            reach = jnp.max(jnp.abs(jnp.sum(ys[:, layout.v], axis=1) - ys[:, layout.sigma_rate])) * model.dt
            none = (jnp.zeros(length, dtype),) * 3 + (jnp.zeros((length, layout.n_modes), dtype),)
            records = jax.lax.cond(jnp.min(gap) <= 4.0 * reach + 1e-3, all_records, lambda *_: none, *rec_args)
        events = jnp.stack(records[:3], axis=1)
        if observe:
            sums, extrema = window_terms(sums, extrema, prev, ys, records, n)

        hit = events[:, 0] > 0
        seen = jnp.cumsum(hit, dtype=jnp.int32)
        rows = jnp.stack([n.astype(dtype), events[:, 1], events[:, 2]], axis=1)
        # buffer slot j takes this chunk's (j - counters[1])-th hit, found by binary search: a
        # gather, not a scatter, which would keep XLA from compiling the chunk loop whole
        # (`afmjax.xla_loops`); the same rows as writing each hit at its rank
        nth = jnp.arange(run.max_impacts, dtype=jnp.int32) - counters[1]
        step = jnp.searchsorted(seen, nth + 1, side="left", method="scan")
        new = (nth >= 0) & (nth < seen[-1])
        ibuf = jnp.where(new[:, None], rows[jnp.clip(step, 0, length - 1)], ibuf)
        z_tip = jnp.sum(ys[:, layout.z], axis=1)
        bad = ~jnp.isfinite(z_tip) | (jnp.abs(z_tip) > _RUNAWAY_NM)
        if controlled:  # a NaN base leaves the tip's force finite (no contact): flag it itself
            bad = bad | ~jnp.isfinite(ys[:, layout.loop.start])
        first_bad = jnp.where(jnp.any(bad), n[jnp.argmax(bad)], -1)
        diverged = jnp.where(counters[2] < 0, first_bad, counters[2])
        counters = jnp.stack([counters[0] + length, counters[1] + jnp.sum(hit, dtype=jnp.int32), diverged])
        counters = counters.astype(jnp.int32)
        if run.progress and index is not None:  # a host callback costs ~0.5 ms: report ~100 times per run
            every = max(1, run.n_steps // run.chunk // 100)
            steps = (index + 1) * run.chunk
            jax.lax.cond(index % every == 0, lambda: jax.debug.callback(report_steps, steps), lambda: None)

        k = run.record_every
        rec = length // k
        if rec == 0:  # a tail shorter than one record leaves no trace row
            return (y_end, (sums, extrema), ibuf, counters), empty_trace(params.n_tones, dtype)
        sub = ys[k - 1 : rec * k : k]
        hits = jnp.sum(events[: rec * k, 0].reshape(rec, k), axis=1)
        if controlled:
            base = sub[:, layout.loop.start]
            estimate = jax.vmap(lambda r: loop_amplitude(run.loop, r[layout.loop], r[layout.sigma]))(sub)
        else:
            base = jnp.broadcast_to(model.base, hits.shape)
            estimate = jnp.zeros_like(hits)
        trace = Trace(
            jnp.sum(sub[:, layout.z], axis=1),
            sub[:, layout.sigma],
            hits,
            base,
            estimate,
            record_harmonics(ys[: rec * k], z_tip[: rec * k], layout, k),
        )
        return (y_end, (sums, extrema), ibuf, counters), trace

    if initial is not None:
        y0 = jnp.asarray(initial, dtype)
    else:
        y0 = initial_state(model, surface, layout, run.start, key=init_key)
        if controlled:
            free = free_lockin(model, 0) if run.start == "free" else None
            start = loop_init(run.loop, consts, model.dt, dtype, sigma0=y0[layout.sigma], free_response=free)
            y0 = jnp.concatenate([y0, start])
    if run.mode == "exact" and run.impact == "reset":
        y0 = project_onto_surface(model, y0, layout)  # a start inside the sample is carried onto it
    if run.observe != "full":
        parts = lambda x: _parts(x, thermal, detector)  # noqa: E731
        if run.observe in ("loop", "image"):
            return _observe_loop(model, surface, run, layout, A, consts, y0, step_opts, step_noise, parts, step_inputs)
        return _observe_tones(model, surface, run, layout, A, y0, step_opts, step_noise, parts, step_inputs)
    starts = (A.init(dtype), jnp.zeros((run.max_impacts, 3), dtype), jnp.array([0, 0, -1], dtype=jnp.int32))
    carry = (y0, *batched_like(starts, y0))  # the sums, impacts and counters (`afmjax.batching`)
    # chunks that end before the window need no observables: a static split, so that vmap
    # (which would turn a traced condition into computing both branches) keeps the saving
    n_chunks = run.n_steps // run.chunk
    n_quiet = min(run.window_start // run.chunk, n_chunks)
    traces, first = [], 0
    for count, observe in ((n_quiet, False), (n_chunks - n_quiet, True)):
        if count:
            # the scan's own index (never batched under vmap) numbers the chunks: their first
            # steps, and with progress the reporting chunks
            index = jnp.arange(first, first + count)
            body = jax.checkpoint(lambda c, i, observe=observe: chunk(c, run.chunk, observe, i * run.chunk, i))
            carry, tr = jax.lax.scan(body, carry, index, length=count)
            traces.append(jax.tree.map(lambda a: a.reshape(-1, *a.shape[2:]), tr))
            first += count
    tail = run.n_steps - n_chunks * run.chunk
    if tail:
        carry, tail_trace = chunk(carry, tail, first=n_chunks * run.chunk)
        traces.append(tail_trace)
    trace = join_traces(traces) if traces else empty_trace(params.n_tones, dtype)
    y, acc, ibuf, counters = carry
    return Result(y, A.pack(acc), ibuf, counters, trace, model)


def _parts(x, thermal: bool, detector: bool):
    """A step's draws ``x`` as (thermal draws or None, detector draws or None): the detector's two
    are the noise on the deflection (which the loop reads) and on its 90-degree phase-shifted
    copy (which Q-control feeds back, `afmjax.integrator`)."""
    if x is None:
        return None
    return (x if thermal else None), ((x[-2], x[-1]) if detector else None)


def _observed_records(run: Run, one_step, y0, extra, n_sums: int, row, width: int, step_noise, step_inputs):
    """The scan of the observing runs ('loop', 'tones'): chunks (checkpointed) of trace records of
    steps. ``one_step((y, n, sums, extra), draw, inputs) -> (carry, None)`` adds its terms to the
    record's ``n_sums`` scalar sums (each a scalar of its own: a packed vector updated by slices
    costs ~2x); a record's sums start from zero and are added to the run's totals with a Kahan
    compensation at its end (float32 error ~1e-5 of a record's sum, none growing with the run;
    a compensation in every step measured ~1.4x the cost of the whole step). ``row(y, totals,
    sums)``: the record's trace row, ``width`` values, from the state, the run's totals and the
    record's own sums. Returns ((y, n, extra), totals, rows (records, width))."""
    dtype = run.dtype
    k = run.record_every
    zeros = batched_like((jnp.zeros((), dtype),) * n_sums, y0)  # batched where y0 is (`afmjax.batching`)

    def masked(carry, x, inputs):  # a step past the run's end leaves the carry as it was
        new, _ = one_step(carry, x, inputs)
        return jax.tree.map(lambda a, b: jnp.where(carry[1] < run.n_steps, a, b), new, carry), None

    stepping = one_step if run.n_steps % run.chunk == 0 else masked

    def block(carry, length):
        (y, n, extra), totals, comps = carry
        z = step_noise(n, length)  # the record's draws
        inputs = step_inputs(n + jnp.arange(length, dtype=n.dtype))
        # batched, the steps carry the state as a tuple of slots (see `step_ahead`), packed per record
        y = tuple(y) if run.batched else y
        (y, n, sums, extra), _ = _scan_held(stepping, (y, n, zeros, extra), z, inputs, length, run.noise_hold)
        y = jnp.stack(y) if run.batched else y
        added = [kahan_add(a, q, c) for a, q, c in zip(totals, sums, comps, strict=True)]
        return ((y, n, extra), tuple(a for a, _ in added), tuple(c for _, c in added)), sums

    def record(carry, _):
        carry, sums = block(carry, k)
        return carry, row(carry[0][0], carry[1], sums)

    n0 = jnp.zeros((), jax.dtypes.canonicalize_dtype(np.int64))
    carry = ((y0, n0, batched_like(extra, y0)), zeros, zeros)
    # whole chunks, the last one's steps past the run's end leaving the carry as it was (the draws
    # and the sums are per step, so the numbers are those of a shorter last chunk): one copy of the
    # step in the program, where a remainder scanned apart made up to three more (measured: the
    # tuners' objective compiled in ~0.6x the time and traced in ~0.5x)
    body = jax.checkpoint(lambda c, _: jax.lax.scan(record, c, None, length=run.chunk // k))
    carry, rows = jax.lax.scan(body, carry, None, length=-(-run.n_steps // run.chunk))
    return carry[0], carry[1], rows.reshape(-1, width)[: run.n_steps // k]


def _diverged_at(run: Run, z_rows, z_end, b_rows=None, b_end=None):
    """The first step of a record whose tip deflection (or base) is not finite or ran away, -1
    if none: divergence at record resolution (a non-finite state stays non-finite)."""
    k = run.record_every
    z = jnp.concatenate([z_rows, z_end[None]])
    bad = ~jnp.isfinite(z) | (jnp.abs(z) > _RUNAWAY_NM)
    if b_rows is not None:
        bad = bad | ~jnp.isfinite(jnp.concatenate([b_rows, b_end[None]]))
    at = jnp.minimum((jnp.arange(z.shape[0]) + 1) * k - 1, run.n_steps - 1)
    return jnp.where(jnp.any(bad), at[jnp.argmax(bad)], -1)


def _observe_loop(
    model: Model, surface, run: Run, layout: Layout, A: Acc, consts, y0, step_opts, step_noise, parts, step_inputs
) -> Result:
    """The ``observe='loop'`` scan (`_observed_records`): the loop's window sums, the step count,
    impacts and the peak force carried through the step loop (no state is emitted but one per
    record); ``observe='image'`` also each record's tone harmonics, summed in the step loop."""
    dtype = run.dtype
    dt = model.dt
    n_terms = 4 + len(A.LOOP)  # count, impacts, their speeds, the sample's loss, then the loop block
    k, tones = run.record_every, layout.n_tones if run.observe == "image" else 0

    def one_step(carry, x, row):
        y, n, sums, peak = carry
        ahead, ff = row
        y1, _, rec = step_ahead(model, surface, y, n, ahead, **step_opts, record=True, noise=parts(x), feedforward=ff)
        force, _, l = interaction(
            model, surface, y, n, layout=layout, mode=run.mode, impact=run.impact, force_model=step_opts["force_model"]
        )
        inside = n >= run.window_start
        w = inside.astype(dtype)
        loss = sample_work(model, layout, y, y1, rec, force, l, run.viscous, step_opts["force_model"])[4]
        terms = (jnp.ones((), dtype), rec[0], rec[0] * rec[2], loss, *loop_terms(run, layout, consts, y, n, dt))
        window = tuple(a + w * q for a, q in zip(sums[:n_terms], terms, strict=True))
        if tones:  # the emitted state's deflection on each tone, Hann-tapered over its record
            wz = record_taper(n % k, k, dtype) * sum(y1[i] for i in range(layout.z.start, layout.z.stop))
            tapered = [wz * y1[s.start + j] for s in (layout.sin, layout.cos) for j in range(tones)]
            window += tuple(a + q for a, q in zip(sums[n_terms:], tapered, strict=True))
        sums = window
        peak = jnp.maximum(peak, jnp.where(inside, force, -BIG))
        return (y1, n + 1, sums, peak), None

    def row(y, totals, sums):
        estimate = loop_amplitude(run.loop, y[layout.loop], y[layout.sigma])
        values = [jnp.sum(y[layout.z]), y[layout.sigma], totals[1], y[layout.loop.start], estimate]
        return jnp.stack(values + [record_scale(k) * q for q in sums[n_terms:]])

    peak0 = jnp.asarray(-BIG, dtype)
    width, all_terms = 5 + 2 * tones, n_terms + 2 * tones
    (y, _, peak), sums, rows = _observed_records(
        run, one_step, y0, peak0, all_terms, row, width, step_noise, step_inputs
    )
    # impacts per record from the running count; the tone harmonics only with observe='image'
    hits = jnp.diff(rows[:, 2], prepend=jnp.zeros((1,), dtype))
    harmonics = rows[:, 5:].reshape(-1, 2, tones).transpose(0, 2, 1) if tones else None
    trace = Trace(
        rows[:, 0],
        rows[:, 1],
        hits,
        rows[:, 3],
        rows[:, 4],
        jnp.full((rows.shape[0], layout.n_tones, 2), jnp.nan, dtype) if harmonics is None else harmonics,
    )
    acc = jnp.full(A.n_sums + len(A.EXTREMA), jnp.nan, dtype)
    for i, name in enumerate(("count", "impacts", "sum_speed", "sample_loss")):
        acc = acc.at[A.index(name)].set(sums[i])
    acc = acc.at[A.block("loop")].set(jnp.stack(sums[4:n_terms])).at[A.index("max_force")].set(peak)
    diverged = _diverged_at(run, rows[:, 0], jnp.sum(y[layout.z]), rows[:, 3], y[layout.loop.start])
    counters = jnp.stack([jnp.asarray(run.n_steps), sums[1].astype(jnp.int32), diverged]).astype(jnp.int32)
    return Result(y, acc, jnp.zeros((run.max_impacts, 3), dtype), counters, trace, model)


def _observe_tones(
    model: Model, surface, run: Run, layout: Layout, A: Acc, y0, step_opts, step_noise, parts, step_inputs
):
    """The ``observe='tones'`` scan (`_observed_records`): the tip deflection's first harmonic at
    each tone over its window (the sums of `afmjax.observables.tone_lockin`) and the window's
    step count, carried through the step loop; nothing else is observed (the rest NaN, impacts
    not counted). What an APD sweep reads, at about the step's own cost."""
    dtype = run.dtype
    n_tones = layout.n_tones
    z_slots = range(layout.z.start, layout.z.stop)

    def one_step(carry, x, row):
        y, n, sums, extra = carry
        ahead, ff = row
        y1, _ = step_ahead(model, surface, y, n, ahead, **step_opts, noise=parts(x), feedforward=ff)
        z_tip = sum(y[i] for i in z_slots)
        wk = tone_taper(n, run, dtype)
        terms = [(n >= run.window_start).astype(dtype)]
        for j in range(n_tones):
            w = wk[j]
            terms += [w, w * z_tip * y[layout.sin.start + j], w * z_tip * y[layout.cos.start + j]]
        return (y1, n + 1, tuple(a + q for a, q in zip(sums, terms, strict=True)), extra), None

    def row(y, totals, sums):
        return jnp.stack([jnp.sum(y[layout.z]), y[layout.sigma]])

    (y, _, _), sums, rows = _observed_records(run, one_step, y0, (), 1 + 3 * n_tones, row, 2, step_noise, step_inputs)
    nan = jnp.full(rows.shape[0], jnp.nan, dtype)
    trace = Trace(
        rows[:, 0],
        rows[:, 1],
        nan,
        jnp.broadcast_to(model.base, nan.shape),
        nan,
        jnp.full((rows.shape[0], n_tones, 2), jnp.nan, dtype),
    )
    acc = jnp.full(A.n_sums + len(A.EXTREMA), jnp.nan, dtype).at[A.index("count")].set(sums[0])
    for name, j in (("tone_count", 1), ("tone_sin", 2), ("tone_cos", 3)):
        acc = acc.at[A.block(name)].set(jnp.stack(sums[j::3]))
    counters = jnp.stack([jnp.asarray(run.n_steps), 0, _diverged_at(run, rows[:, 0], jnp.sum(y[layout.z]))])
    return Result(y, acc, jnp.zeros((run.max_impacts, 3), dtype), counters.astype(jnp.int32), trace, model)


_simulate_jit = jax.jit(_simulate, static_argnames=("run",))


def translate_state(state, params: Params, run: Run, dh):
    """An engaged state moved up by ``dh`` [nm, internal] with its sample: base, the controller's
    integral (its output follows) and the piezo command shift together, the sample height slot
    becomes the old one + dh; deflections and the loop's other memory are unchanged. Starts a
    closed-loop run engaged over a sample of another height (`afmjax.imaging`)."""
    layout = Layout(params.n_modes, params.n_tones, loop_size(run.loop) if run.loop is not None else 0)
    state = jnp.asarray(state)
    dh = jnp.asarray(dh, state.dtype)
    state = state.at[layout.sigma].add(dh)
    if run.loop is None:
        return state
    return state.at[layout.loop.start + jnp.asarray(loop_shifted_slots(run.loop))].add(dh)


def simulate_timed(params: Params, surface: surf.Surface, run: Run, *, initial=None, control=None, key=None):
    """`simulate`, compiled ahead of time: returns (result, compile seconds, run seconds)."""
    _check_call(params, run, key)
    t0 = time.perf_counter()
    compiled = _simulate_jit.lower(params, surface, run, initial, control, key).compile()
    t1 = time.perf_counter()
    result = jax.block_until_ready(compiled(params, surface, initial, control, key))
    return result, t1 - t0, time.perf_counter() - t1


def _check_call(params: Params, run: Run, key):
    if run.x64 and not jax.config.read("jax_enable_x64"):
        raise ParameterError("x64", True, 'needs jax.config.update("jax_enable_x64", True) first')
    for source, name in zip(NOISE, ("temperature", "detector_noise"), strict=True):
        value = getattr(params, name)
        if source == "detector" and run.loop is None and not _q_controlled(params):
            continue
        if source not in run.noise and not isinstance(value, jax.core.Tracer) and np.any(np.asarray(value) > 0):
            raise ParameterError(
                "noise",
                run.noise,
                f"to include {source!r} when {name} > 0 (make_run(..., noise=...) or make the run from these params)",
            )
    if key is None and (run.noise or run.start == "thermal"):
        raise ParameterError(
            "key", None, "a random key (key=jax.random.key(seed)) for a run with noise or a thermal start"
        )
    eta = params.eta
    if not run.viscous and not isinstance(eta, jax.core.Tracer) and np.any(np.asarray(eta) > 0):
        raise ParameterError(
            "viscous", False, "True when eta > 0 (make_run(..., viscous=True) or make the run from these params)"
        )


def _q_controlled(params: Params) -> bool:
    """Whether Q-control may be on (a traced gain may be)."""
    return isinstance(params.q_gain, jax.core.Tracer) or bool(np.any(np.asarray(params.q_gain) != 0))


def simulate(
    params: Params,
    surface: surf.Surface,
    run: Run,
    *,
    initial: jax.Array | None = None,
    control: Control | None = None,
    key: jax.Array | None = None,
    throw: bool = False,
    feedforward: Profile | None = None,
) -> Result:
    """Integrate ``params`` over ``surface`` with the static settings ``run``.

    Pure and jit-compiled; `vmap` and `grad` apply to the numeric leaves of ``params``,
    ``surface``, ``initial`` and ``control``.

    Args:
        params: the cantilever, drive and sample (SI).
        surface: the sample's height profile and scan (`afmjax.Surface`, SI).
        run: the static settings (`afmjax.make_run`).
        initial: a packed state to start from (``Result.state`` of an earlier run, e.g. an
            engaged steady state, `afmjax.engaged_state`); otherwise ``run.start`` decides.
        control: the feedback loop's numeric settings (`afmjax.Control`) when ``run.loop`` is
            set; the base then starts at ``params.base`` and follows the controller.
        key: the trajectory's random key (`jax.random.key`), needed when the run has noise
            (``run.noise``) or a 'thermal' start; vmap over keys for independent trajectories.
        throw: raise `SimulationDiverged` when the run (any run of a batch) left the finite
            range; only outside a transformation (inside, call `check_finite` on the result).
        feedforward: the profile added to the base command (`afmjax.feedforward.Profile`), for
            a loop with ``feedforward``; None: zero.

    Returns:
        A `Result` in internal units (`afmjax.observables` converts to SI).
    """
    _check_call(params, run, key)
    result = _simulate_jit(params, surface, run, initial, control, key, feedforward)
    if throw:
        if isinstance(result.counters, jax.core.Tracer):
            raise ParameterError("throw", True, "False inside jit/vmap/grad (check the result with check_finite)")
        check_finite(result, run)
    return result


def check_finite(result: Result, run: Run) -> None:
    """Raise `SimulationDiverged` if the run (or any run of a vmapped batch) left the finite range."""
    check_counters(result.counters, run)


def check_counters(counters, run: Run) -> None:
    """`check_finite` on runs' ``counters`` alone (`Result.counters`, any leading batch axes: the
    scans of a raster, say)."""
    steps = np.asarray(counters).reshape(-1, 3)[:, 2]
    if np.any(steps >= 0):
        step = int(steps[steps >= 0].min())
        raise SimulationDiverged(step, step * run.dt)
