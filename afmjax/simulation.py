"""The simulation: `make_run` fixes the static run settings, `simulate` runs the scan.

The scan is nested: an outer `lax.scan` over records (one decimated trace row each, wrapped in
`jax.checkpoint` so reverse-mode memory grows with the number of records, not of steps) and an
inner unrolled `lax.scan` over the steps of one record. Window observables are running
reductions in the carry, so memory never grows with the number of steps.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import surfaces as surf
from .contact import MIN_CONTACT_STEPS
from .errors import ParameterError
from .integrator import Layout, initial_state, project_onto_surface, step
from .model import Model, build_model
from .params import Params

__all__ = ["Run", "Result", "Acc", "make_run", "simulate", "MODES", "IMPACTS", "STARTS"]

MODES = ("exact", "smooth")
IMPACTS = ("reset", "none")
STARTS = ("rest", "free")
MAX_OMEGA_DT = 0.1  # >= 63 steps per period of the fastest mode or tone
_BIG = 1e30
_RUNAWAY_NM = 1e6  # |deflection| beyond 1 mm means the integration blew up
_CHUNK_IMPACTS = 4  # impacts kept per record (the count is always exact)


@dataclasses.dataclass(frozen=True)
class Run:
    """Static run settings (hashable: a new value compiles a new scan).

    ``dt`` [s]; ``n_steps``; ``window_start``: first step of the observation window (whole
    periods of the lowest tone); ``tone_window_start``: per tone, the first step of the longest
    whole number of that tone's periods inside the window; ``record_every``: steps per trace row.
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

    @property
    def dtype(self):
        return jnp.float64 if self.x64 else jnp.float32

    @property
    def n_records(self) -> int:
        return self.n_steps // self.record_every


class Acc(NamedTuple):
    """Layout of the running reductions for N modes and K tones.

    Two vectors travel in the carry: ``sums`` (window sums, `SUMS` then the per-mode and per-tone
    `BLOCKS`) and ``extrema`` (running maxima of `EXTREMA`; minima are stored negated). Each is
    updated by one vector expression per step: many small scalar updates stop XLA's CPU backend
    from compiling the step loop into a single kernel and cost ~50x in speed.
    """

    n_modes: int
    n_tones: int
    SUMS = (
        "count",
        "sum_z",
        "impacts",
        "sum_speed",
        "dissipated",
        "virial",
        "drive_work",
        "damping_loss",
        "energy_start",
    )
    BLOCKS = ("transfer", "mode_sin", "mode_cos", "tone_count", "tone_sin", "tone_cos")
    EXTREMA = ("max_z", "neg_min_z", "neg_min_l", "max_force")

    def _sizes(self):
        return [self.n_tones if key.startswith("tone") else self.n_modes for key in self.BLOCKS]

    @property
    def n_sums(self):
        return len(self.SUMS) + sum(self._sizes())

    def index(self, name):
        """Position of a scalar in the packed vector (sums first, then extrema)."""
        if name in self.SUMS:
            return self.SUMS.index(name)
        return self.n_sums + self.EXTREMA.index(name)

    def block(self, name):
        o = len(self.SUMS)
        for key, size in zip(self.BLOCKS, self._sizes()):
            if key == name:
                return slice(o, o + size)
            o += size
        raise KeyError(name)

    def init(self, dtype):
        return jnp.zeros(self.n_sums, dtype), jnp.full(len(self.EXTREMA), -_BIG, dtype)

    def pack(self, acc):
        return jnp.concatenate(acc)


class Result(NamedTuple):
    """Raw simulation output (internal units; see `afmjax.observables` for SI).

    ``state`` final packed state; ``acc`` window reductions (layout `Acc`); ``impacts`` (M, 3)
    first M impacts as (step index, crossing fraction of that step, approach speed [nm/us]); ``counters`` int32 (steps done,
    total impacts, first diverged step or -1); ``trace`` (records, 3): tip deflection [nm] and
    sample height [nm] at each record's end, impacts during the record;
    ``model`` the internal-unit constants used.
    """

    state: jnp.ndarray
    acc: jnp.ndarray
    impacts: jnp.ndarray
    counters: jnp.ndarray
    trace: jnp.ndarray
    model: Model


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
) -> Run:
    """Validate the run settings against ``params`` and build a `Run`.

    ``dt`` [s]; ``periods`` run length and ``window`` observation window, both in periods of the
    lowest drive tone; ``records``: about how many trace rows to keep.
    """
    for name, val, allowed in (("mode", mode, MODES), ("impact", impact, IMPACTS), ("start", start, STARTS)):
        if val not in allowed:
            raise ParameterError(name, val, f"one of {', '.join(allowed)}")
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
    n_window = max(1, int(round(window / f_low / dt)))
    if n_steps < 1:
        raise ParameterError("periods", periods, "a run of at least one step")
    tone_start = []
    for fk in np.asarray(params.drive_frequency, dtype=float):
        whole = max(1, math.floor(window * fk / f_low + 1e-9))
        tone_start.append(n_steps - min(n_steps, int(round(whole / fk / dt))))
    return Run(
        dt=float(dt),
        n_steps=n_steps,
        window_start=n_steps - min(n_window, n_steps),
        tone_window_start=tuple(tone_start),
        record_every=max(1, n_steps // int(records)),
        mode=mode,
        impact=impact,
        start=start,
        x64=bool(x64),
        max_impacts=int(max_impacts),
        unroll=int(unroll),
    )


def _step_terms(out, model: Model, A: Acc):
    """Per-step quantities, unweighted, packed in one vector: sum terms, extrema, impact time."""
    dt = model.dt
    v_tip = jnp.sum(out.v_mid)
    mode_work = out.force * out.v_mid * dt + out.impulse_work  # work done on each mode by the sample
    energy = 0.5 * jnp.sum(model.m * (out.v_mid**2 + model.w2 * out.z_modes**2))
    own = _own_tones(A)
    one = jnp.ones_like(out.sin)
    scalars = jnp.stack(
        [
            jnp.ones_like(out.z_tip),
            out.z_tip,
            out.impact,
            out.impact * out.impact_speed,
            -jnp.sum(mode_work),
            out.force * out.z_tip * dt,
            out.drive * v_tip * dt,
            jnp.sum(model.m * model.g * out.v_mid**2) * dt,
            energy,
            out.z_tip,
            -out.z_tip,
            -out.distance,
            out.force,
            out.impact_fraction,
            out.impact_speed,
        ]
    )
    blocks = [
        -mode_work,
        out.z_modes * out.sin[own],
        out.z_modes * out.cos[own],
        one,
        out.z_tip * out.sin,
        out.z_tip * out.cos,
    ]
    return jnp.concatenate([scalars] + blocks)


def _weights(n, run: Run, A: Acc, dtype):
    """Per-term weights of the sums at step ``n``: window masks, per tone for the lock-in."""
    w = (n >= run.window_start).astype(dtype)
    # lock-in taper: (4u(1-u))^2 over each tone's window, smooth like a Hann window, so that a
    # strong tone (mode 1 in bimodal runs) does not leak into a weak one's projection
    start = jnp.asarray(run.tone_window_start)
    length = run.n_steps - start
    u = (n - start + 0.5).astype(dtype) / length.astype(dtype)
    wk = jnp.where((u > 0) & (u < 1), (4.0 * u * (1.0 - u)) ** 2, 0.0)
    own = _own_tones(A)
    n_s = len(A.SUMS)
    return jnp.concatenate(
        [
            jnp.broadcast_to(w, (n_s - 1,)),
            (n == run.window_start).astype(dtype)[None],
            jnp.broadcast_to(w, (A.n_modes,)),
            wk[own],
            wk[own],
            wk,
            wk,
            wk,
        ]
    )


def _own_tones(A: Acc):
    """Mode i is read at tone i (tone k is calibrated on mode k); modes beyond K at the last."""
    return np.minimum(np.arange(A.n_modes), A.n_tones - 1)


def _simulate(params: Params, surface: surf.Surface, run: Run, initial=None) -> Result:
    dtype = run.dtype
    model = build_model(params, run.dt, dtype)
    surface = surf.to_internal(surface, dtype)
    layout = Layout(params.n_modes, params.n_tones)
    A = Acc(params.n_modes, params.n_tones)

    n_s = len(A.SUMS)
    sum_index = np.r_[0:n_s, n_s + 6 : n_s + 6 + A.n_sums - n_s]
    i_hit, i_z = A.SUMS.index("impacts"), A.SUMS.index("sum_z")
    B = _CHUNK_IMPACTS
    ny = layout.size
    # inner carry: one vector [y, sums, extrema, B impact times, B impact speeds, hits, diverged]
    o_sum, o_ext = ny, ny + A.n_sums
    # impacts of the record: B step indices, B crossing fractions, B speeds. Step indices are
    # stored apart from the fraction because a float32 time in us would round to ~1e-5 us.
    o_bn = o_ext + len(A.EXTREMA)
    o_bt, o_bs, o_hits = o_bn + B, o_bn + 2 * B, o_bn + 3 * B
    slots = jnp.arange(B, dtype=dtype)

    def one_step(carry, _):
        C, n = carry
        y_new, out = step(
            model, surface, C[:ny], n, layout=layout, mode=run.mode, impact=run.impact, force_model=params.force_model
        )
        # XLA's CPU runtime runs each kernel of a loop body as a separate task; a body split into
        # many kernels is ~50x slower per step. Packing the step into one barrier-materialised
        # vector and the carry into one vector keeps the body to a few kernels.
        y_new, out = jax.lax.optimization_barrier((y_new, out))
        q = _step_terms(out, model, A)
        inw = n >= run.window_start
        sums = C[o_sum:o_ext] + _weights(n, run, A, dtype) * q[sum_index]
        ext = C[o_ext:o_bn]
        ext = jnp.where(inw, jnp.maximum(ext, q[n_s : n_s + 4]), ext)
        hits = C[o_hits]
        put = (q[i_hit] > 0) & (slots == hits)
        steps = jnp.where(put, n.astype(dtype), C[o_bn:o_bt])
        fracs = jnp.where(put, q[n_s + 4], C[o_bt:o_bs])
        speeds = jnp.where(put, q[n_s + 5], C[o_bs:o_hits])
        bad = ~jnp.isfinite(q[i_z]) | (jnp.abs(q[i_z]) > _RUNAWAY_NM)
        div = C[o_hits + 1]
        div = jnp.where((div < 0) & bad, n.astype(dtype), div)
        C = jnp.concatenate([y_new, sums, ext, steps, fracs, speeds, jnp.stack([hits + q[i_hit], div])])
        return (C, n + 1), None

    def chunk(carry, length):
        y, (sums, extrema), ibuf, counters = carry
        C = jnp.concatenate(
            [y, sums, extrema, jnp.zeros(3 * B, dtype), jnp.stack([jnp.zeros((), dtype), counters[2].astype(dtype)])]
        )
        (C, n), _ = jax.lax.scan(one_step, (C, counters[0]), None, length=length, unroll=min(run.unroll, length))
        chits = C[o_hits].astype(jnp.int32)
        rank = counters[1] + jnp.arange(B, dtype=jnp.int32)
        slot = jnp.where((jnp.arange(B) < chits) & (rank < run.max_impacts), rank, run.max_impacts)
        rows = jnp.stack([C[o_bn:o_bt], C[o_bt:o_bs], C[o_bs:o_hits]], axis=1)
        ibuf = ibuf.at[slot].set(rows, mode="drop")
        counters = jnp.stack([n, counters[1] + chits, C[o_hits + 1].astype(jnp.int32)])
        return (C[:ny], (C[o_sum:o_ext], C[o_ext:o_bn]), ibuf, counters), chits

    @jax.checkpoint
    def record(carry, _):
        carry, chits = chunk(carry, run.record_every)
        y = carry[0]
        return carry, jnp.stack([jnp.sum(y[layout.z]), y[layout.sigma], chits.astype(dtype)])

    y0 = initial_state(model, surface, layout, run.start) if initial is None else jnp.asarray(initial, dtype)
    if run.mode == "exact" and run.impact == "reset":
        y0 = project_onto_surface(model, y0, layout)  # a start inside the sample is carried onto it
    carry = (y0, A.init(dtype), jnp.zeros((run.max_impacts, 3), dtype), jnp.array([0, 0, -1], dtype=jnp.int32))
    carry, trace = jax.lax.scan(record, carry, None, length=run.n_records)
    tail = run.n_steps - run.n_records * run.record_every
    if tail:
        carry, _ = chunk(carry, tail)
    y, acc, ibuf, counters = carry
    return Result(y, A.pack(acc), ibuf, counters, trace, model)


_simulate_jit = jax.jit(_simulate, static_argnames=("run",))


def simulate(params: Params, surface: surf.Surface, run: Run, *, initial=None) -> Result:
    """Integrate ``params`` over ``surface`` with the static settings ``run``.

    ``initial``: optional packed state to start from (``Result.state`` of an earlier run, e.g.
    an engaged steady state); otherwise ``run.start`` decides. Pure and jit-compiled; `vmap` and
    `grad` apply to the numeric leaves of ``params``, ``surface`` and ``initial``. Returns a
    `Result` in internal units.
    """
    if run.x64 and not jax.config.read("jax_enable_x64"):
        raise ParameterError("x64", True, 'needs jax.config.update("jax_enable_x64", True) first')
    return _simulate_jit(params, surface, run, initial)
