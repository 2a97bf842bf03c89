"""Nonlinear dynamics: steady states continued along a parameter, stroboscopic (Poincare)
samples, a classification of the motion and its largest Lyapunov exponent.

A steady state is two runs: ``periods - window`` periods to settle, then ``window`` periods that
are observed (window observables of `afmjax.observables.summary`, and the tip deflection
sampled once per drive period at the drive phase 0, interpolated between steps). Continuation
starts each point from the previous point's final state, as a slow approach of the base does;
the drive phase travels in the state, so the drive continues without a jump.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import surfaces as surf
from . import units
from .errors import ParameterError
from .integrator import Layout, initial_state, step
from .model import build_model
from .observables import summary
from .params import Params, replace
from .run import MODES, make_run
from .simulation import simulate

__all__ = [
    "REGIMES",
    "Steady",
    "steady_state",
    "continuation",
    "approach_retract",
    "bifurcation",
    "regime_map",
    "classify",
    "lyapunov",
    "phase_dissipation",
]

REGIMES = ("free", "period-1", "period-n", "chaotic", "aperiodic", "probe-loss", "diverged")
PERIOD_TOL = 1e-3  # strobe points repeat to 1e-3 of the amplitude: float32 round-off and the
# residual transient (e^-18 after 600 periods at Q = 100) are far below it, a period-2 split is not
MAX_PERIOD = 8


class Steady(NamedTuple):
    """One steady state: ``row`` (window observables, SI-named, see `steady_state`), ``strobe``
    the tip deflection [nm] once per drive period over the window, ``state`` the final packed
    state (to continue from), ``regime`` and ``period`` from `classify`."""

    row: dict
    strobe: np.ndarray
    state: jnp.ndarray
    regime: str
    period: int


def phase_dissipation(params: Params, amplitude_m, phase_rad) -> float:
    """Tip-sample dissipation per period [J] from the first harmonic at the drive (Cleveland et
    al. 1998, in this project's phase convention, phi = -90 deg free at resonance):
    E = pi F0 A (-sin phi) - pi m w0 w A^2 / Q for mode 1 and tone 1, F0 the drive force
    amplitude. Exact for drive work; counts the damping of the first harmonic only."""
    first = (
        float(np.asarray(x).ravel()[0])
        for x in (params.k, params.f, params.Q, params.drive_frequency, params.drive_amplitude)
    )
    k, f0, Q, fd, a_free = first
    w0, w = 2 * math.pi * f0, 2 * math.pi * fd
    m = k / w0**2
    F0 = m * a_free * abs(complex(w0**2 - w**2, w0 * w / Q))
    return math.pi * F0 * amplitude_m * (-math.sin(phase_rad)) - math.pi * m * w0 * w * amplitude_m**2 / Q


def classify(
    strobe,
    *,
    amplitude_nm: float,
    contact: bool,
    lyapunov_per_s: float | None = None,
    probe_loss_fraction: float = 0.0,
    loop: bool = False,
    tol: float = PERIOD_TOL,
    max_period: int = MAX_PERIOD,
) -> tuple[str, int]:
    """Classify a motion from its stroboscopic samples: (regime, period).

    ``diverged`` (non-finite); ``probe-loss`` (a loop whose probe is lost over half the window,
    or, with ``loop``, that never touches the sample in it); ``free`` (no repulsive contact and
    no impact in the window); ``period-1`` / ``period-n``
    (the samples repeat after n <= ``max_period`` periods to ``tol`` of the amplitude);
    otherwise ``chaotic`` when ``lyapunov_per_s`` > 0 is given, else ``aperiodic``. The period
    is 0 where none was found.
    """
    s = np.asarray(strobe, dtype=float)
    if not np.all(np.isfinite(s)) or not math.isfinite(amplitude_nm):
        return "diverged", 0
    if probe_loss_fraction > 0.5 or (loop and not contact):
        return "probe-loss", 0
    if not contact:
        return "free", 1
    scale = tol * max(abs(amplitude_nm), 1e-3)
    for n in range(1, max_period + 1):
        if s.size >= 2 * n + 2 and np.max(np.abs(s[n:] - s[:-n])) <= scale:
            return ("period-1" if n == 1 else "period-n"), n
    if lyapunov_per_s is not None and lyapunov_per_s > 0:
        return "chaotic", 0
    return "aperiodic", 0


def _strobe(trace_z, state0, params: Params, dt: float, m_periods: int):
    """Deflection at drive phase 0 (mod 2 pi) of tone 1, from a per-step trace whose row j is
    the state at (j + 1) dt after ``state0``; linear interpolation (error ~ (w dt)^2 / 8 of A)."""
    layout = Layout(params.n_modes, params.n_tones)
    y0 = np.asarray(state0, dtype=float)
    theta0 = math.atan2(y0[layout.sin][0], y0[layout.cos][0])
    w = 2 * math.pi * float(np.asarray(params.drive_frequency).ravel()[0])
    t_first = ((-theta0) % (2 * math.pi)) / w
    times = t_first + np.arange(m_periods) * (2 * math.pi / w)
    grid = (np.arange(trace_z.size) + 1) * dt
    times = times[times <= grid[-1]]
    z = np.concatenate([[float(np.sum(y0[layout.z]))], np.asarray(trace_z, dtype=float)])
    return np.interp(times, np.concatenate([[0.0], grid]), z)


@dataclasses.dataclass(frozen=True)
class _Runs:
    settle: object
    observe: object
    window: int


def _runs(params: Params, *, dt, periods, window, mode, impact, x64, loop=None) -> _Runs:
    if mode not in MODES:
        raise ParameterError("mode", mode, f"one of {', '.join(MODES)}")
    if not (np.isfinite(periods) and periods > 0):
        raise ParameterError("periods", periods, "a run length > 0 periods")
    if not (np.isfinite(window) and 2 <= window <= periods):
        raise ParameterError("window", window, f"between 2 and the run length ({periods} periods)")
    opts = dict(dt=dt, mode=mode, impact=impact, x64=x64, start="free", loop=loop)
    settle_periods = max(periods - window, 1.0)
    settle = make_run(params, periods=settle_periods, window=min(1.0, settle_periods), records=1, **opts)
    steps = int(round(window / float(np.min(params.drive_frequency)) / dt))
    observe = make_run(params, periods=window, window=window, records=steps, **opts)
    return _Runs(settle, observe, int(math.floor(window)))


def _observe(params, surface, runs: _Runs, initial, dt, control=None) -> Steady:
    settled = simulate(params, surface, runs.settle, initial=initial, control=control)
    y0 = settled.state
    res = simulate(params, surface, runs.observe, initial=y0, control=control)
    s = summary(res, params, runs.observe)
    tone = s["tones"][0]
    a_nm, phase = tone["amplitude_nm"], math.radians(tone["phase_deg"])
    row = {
        "amplitude_nm": a_nm,
        "phase_deg": tone["phase_deg"],
        "min_distance_nm": s["min_distance_nm"],
        "peak_force_nN": s["peak_force_nN"],
        "mean_deflection_nm": s["mean_deflection_nm"],
        "dissipated_energy_aJ_per_period": s["dissipated_energy_aJ_per_period"],
        "phase_dissipation_aJ_per_period": phase_dissipation(params, a_nm * units.LENGTH, phase) / 1e-18,
        "drive_work_aJ_per_period": s["drive_work_aJ_per_period"],
        "damping_loss_aJ_per_period": s["damping_loss_aJ_per_period"],
        "impacts_per_period": s["impacts_per_period"],
        "half_peak_to_peak_nm": s["amplitude_nm"],
    }
    if control is not None:
        row["base_final_nm"] = s["base_final_nm"]
        row["probe_loss_fraction"] = s["probe_loss_fraction"]
    strobe = _strobe(np.asarray(res.trace.deflection), y0, params, dt, runs.window)
    contact = s["impacts_per_period"] > 0 or s["min_distance_nm"] <= float(params.a0) / units.LENGTH
    regime, period = classify(
        strobe,
        amplitude_nm=a_nm,
        contact=contact,
        probe_loss_fraction=row.get("probe_loss_fraction", 0.0),
        loop=control is not None,
    )
    row["regime"], row["period"] = regime, period
    return Steady(row, strobe, res.state, regime, period)


def steady_state(
    params: Params,
    surface: surf.Surface | None = None,
    *,
    dt: float,
    periods: float = 400.0,
    window: float = 100.0,
    mode: str = "exact",
    impact: str = "reset",
    x64: bool = False,
    initial=None,
) -> Steady:
    """The fixed-base steady state of ``params`` over ``surface`` (default: flat at height 0).

    ``dt`` [s]; ``periods`` in all and the observed ``window`` at its end, in drive periods;
    ``initial``: a packed state to start from (`Steady.state`), default the free oscillation.
    The row holds ``amplitude_nm`` and ``phase_deg`` (first harmonic at tone 1),
    ``min_distance_nm``, ``peak_force_nN``, ``mean_deflection_nm``,
    ``dissipated_energy_aJ_per_period`` (work of the tip-sample forces and impulses, negated),
    ``phase_dissipation_aJ_per_period`` (`phase_dissipation`), ``drive_work_aJ_per_period``,
    ``damping_loss_aJ_per_period`` (all harmonics), ``impacts_per_period``,
    ``half_peak_to_peak_nm``, ``regime`` and ``period``.
    """
    surface = surf.flat(0.0) if surface is None else surface
    runs = _runs(params, dt=dt, periods=periods, window=window, mode=mode, impact=impact, x64=x64)
    if initial is None:
        initial = _free_state(params, surface, runs.settle)
    return _observe(params, surface, runs, initial, dt)


def _free_state(params, surface, run):
    model = build_model(params, run.dt, run.dtype)
    layout = Layout(params.n_modes, params.n_tones)
    return initial_state(model, surf.to_internal(surface, run.dtype), layout, "free")


def continuation(
    params_list,
    surface: surf.Surface | None = None,
    *,
    dt: float,
    periods: float = 400.0,
    window: float = 100.0,
    mode: str = "exact",
    impact: str = "reset",
    x64: bool = False,
    initial=None,
    continued: bool = True,
    controls=None,
    loop=None,
    progress=None,
) -> list[Steady]:
    """Steady states of a sequence of parameter sets, each started from the previous one's
    final state (the first from ``initial`` or the free oscillation; ``continued=False``: every
    one from there). With a feedback loop (``loop`` and one `Control` per point in
    ``controls``) every point starts engaging, as the loop does. The run settings come from the
    first set, so every point shares one compiled run. ``progress``: optional callable
    (index, Steady) after each point."""
    params_list = list(params_list)
    if not params_list:
        raise ParameterError("values", [], "at least one point")
    controls = [None] * len(params_list) if controls is None else list(controls)
    surface = surf.flat(0.0) if surface is None else surface
    runs = _runs(params_list[0], dt=dt, periods=periods, window=window, mode=mode, impact=impact, x64=x64, loop=loop)
    if loop is None and initial is None:
        initial = _free_state(params_list[0], surface, runs.settle)
    state, out = initial, []
    for i, (p, c) in enumerate(zip(params_list, controls, strict=True)):
        st = _observe(p, surface, runs, state, dt, control=c)
        out.append(st)
        if continued and loop is None:
            state = st.state
        if progress is not None:
            progress(i, st)
    return out


def _heights(from_nm, to_nm, step_nm):
    for name, v in (("from_nm", from_nm), ("to_nm", to_nm), ("step_nm", step_nm)):
        if not math.isfinite(v):
            raise ParameterError(name, v, "a finite number of nm")
    if step_nm <= 0:
        raise ParameterError("step_nm", step_nm, "a step > 0 nm")
    n = int(math.floor(abs(to_nm - from_nm) / step_nm + 1e-9))
    if n > 100000:
        raise ParameterError("step_nm", step_nm, f"at most 100000 steps between {from_nm} and {to_nm} nm")
    sign = 1.0 if to_nm >= from_nm else -1.0
    return [from_nm + sign * i * step_nm for i in range(n + 1)]


def approach_retract(
    params: Params,
    *,
    from_nm: float,
    to_nm: float,
    step_nm: float,
    dt: float,
    periods: float = 400.0,
    window: float = 100.0,
    mode: str = "exact",
    impact: str = "reset",
    x64: bool = False,
    progress: Callable | None = None,
) -> dict:
    """Amplitude-phase-distance curves, approaching then retracting, each point continued from the last.

    The fixed base b (the rest position above a flat sample at height 0) steps from ``from_nm``
    to ``to_nm`` and back; the retract starts from the approach's last state, at the same height.

    Args:
        params: the cantilever and sample (SI).
        from_nm: the first base height [nm].
        to_nm: the turning base height [nm].
        step_nm: the base step [nm] (> 0).
        dt: time step [s].
        periods: drive periods settled at each point.
        window: observed periods at the end of each point.
        mode: 'exact' or 'smooth'.
        impact: 'reset' or 'none'.
        x64: float64.
        progress: None, or ``progress(i, steady)`` called after each point.

    Returns:
        ``{"approach": rows, "retract": rows}``, each row ``{"base_nm": ..., **Steady.row}``
            (see `steady_state`).
    """
    heights = _heights(from_nm, to_nm, step_nm)
    path = heights + heights[::-1]
    points = [replace(params, base=h * 1e-9) for h in path]
    steady = continuation(
        points, dt=dt, periods=periods, window=window, mode=mode, impact=impact, x64=x64, progress=progress
    )
    rows = [{"base_nm": h} | st.row for h, st in zip(path, steady, strict=True)]
    return {"approach": rows[: len(heights)], "retract": rows[len(heights) :]}


def _with_value(params: Params, control, name: str, value: float):
    """(params, control) with ``name`` set: a numeric `Params` field (per-mode/per-tone fields:
    their first entry, mode 1 or tone 1) or, with a loop, a `Control` field (gains, set-point)."""
    if control is not None and name in {f.name for f in dataclasses.fields(control)}:
        return params, dataclasses.replace(control, **{name: float(value)})
    if name not in {f.name for f in dataclasses.fields(Params)} or name == "force_model":
        extra = " or Control" if control is not None else " (Control fields need a feedback loop)"
        allowed = "a numeric field of Params" + extra
        raise ParameterError("parameter", name, allowed)
    current = getattr(params, name)
    if np.ndim(current) == 0:
        return replace(params, **{name: float(value)}), control
    arr = np.array(current, dtype=float)
    arr[0] = value
    return replace(params, **{name: arr}), control


def _points(params, control, surface, name, values, *, continued, progress, loop=None, **opts):
    """Steady states at each value of ``name`` (see `continuation`)."""
    params_list, controls = zip(*(_with_value(params, control, name, v) for v in values), strict=True)
    return continuation(
        params_list, surface, continued=continued, controls=controls, loop=loop, progress=progress, **opts
    )


def bifurcation(
    params: Params,
    name: str,
    values,
    *,
    dt: float,
    periods: float = 400.0,
    window: float = 64.0,
    mode: str = "exact",
    impact: str = "reset",
    x64: bool = False,
    continued: bool = True,
    control=None,
    loop=None,
    surface: surf.Surface | None = None,
    progress=None,
) -> dict:
    """Stroboscopic samples against one parameter: a `Params` field in SI (per-mode or per-tone
    fields: the first entry) or, with a feedback loop (``control``, ``loop``), a `Control` field
    such as a gain. ``continued``: each fixed-base value starts from the previous one's state
    (otherwise from the free oscillation; loop runs always start engaging). Returns
    ``{"parameter", "values", "strobe_nm" (per value), "regimes", "periods", "rows"}``."""
    values = [float(v) for v in values]
    if not values:
        raise ParameterError("values", [], "at least one value")
    steady = _points(
        params,
        control,
        surface,
        name,
        values,
        continued=continued,
        progress=progress,
        dt=dt,
        periods=periods,
        window=window,
        mode=mode,
        impact=impact,
        x64=x64,
        loop=loop,
    )
    return {
        "parameter": name,
        "values": values,
        "strobe_nm": [st.strobe.tolist() for st in steady],
        "regimes": [st.regime for st in steady],
        "periods": [st.period for st in steady],
        "rows": [st.row for st in steady],
    }


def regime_map(
    params: Params,
    x: tuple[str, list],
    y: tuple[str, list],
    *,
    dt: float,
    periods: float = 400.0,
    window: float = 64.0,
    mode: str = "exact",
    impact: str = "reset",
    x64: bool = False,
    control=None,
    loop=None,
    surface: surf.Surface | None = None,
    progress=None,
) -> dict:
    """The motion's regime over a 2-D grid of two parameters ``x`` = (name, values) and ``y``
    (as `bifurcation`; every point starts afresh). Returns ``{"x", "y", "x_values",
    "y_values", "regimes" (len(y) lists of len(x)), "periods", "amplitude_nm", "phase_deg"}``."""
    (xn, xv), (yn, yv) = x, y
    xv, yv = [float(v) for v in xv], [float(v) for v in yv]
    if not xv or not yv:
        raise ParameterError("values", [], "at least one value on each axis")
    rows = []
    for j, v in enumerate(yv):
        p, c = _with_value(params, control, yn, v)
        tick = None if progress is None else (lambda i, st, j=j: progress(j * len(xv) + i, st))
        rows.append(
            _points(
                p,
                c,
                surface,
                xn,
                xv,
                continued=False,
                progress=tick,
                dt=dt,
                periods=periods,
                window=window,
                mode=mode,
                impact=impact,
                x64=x64,
                loop=loop,
            )
        )
    return {
        "x": xn,
        "y": yn,
        "x_values": xv,
        "y_values": yv,
        "regimes": [[st.regime for st in r] for r in rows],
        "periods": [[st.period for st in r] for r in rows],
        "amplitude_nm": [[st.row["amplitude_nm"] for st in r] for r in rows],
        "phase_deg": [[st.row["phase_deg"] for st in r] for r in rows],
    }


def _lyapunov_fn(params, surface, dt, periods, transient, mode, impact, x64, steps_per_period):
    dtype = jnp.float64 if x64 else jnp.float32
    model = build_model(params, dt, dtype)
    surface = surf.to_internal(surface, dtype)
    layout = Layout(params.n_modes, params.n_tones)
    # the viscous contact where eta is known to be on (a traced eta leaves it out, as make_run does)
    viscous = not isinstance(params.eta, jax.core.Tracer) and float(params.eta) > 0
    opts = dict(layout=layout, mode=mode, impact=impact, force_model=params.force_model, viscous=viscous)
    N = params.n_modes
    phys = jnp.zeros(layout.size, dtype).at[: 2 * N].set(1.0)
    # energy metric (m w^2 z^2 + m v^2): over one period a linear oscillator's tangent then
    # shrinks by e^(-g T / 2) whatever its phase; a plain (z, v) norm would add a drift of the
    # phase-dependent part when the period is not a whole number of steps
    metric = jnp.zeros(layout.size, dtype).at[:N].set(model.m * model.w2).at[N : 2 * N].set(model.m)

    def advance(y, n):
        return step(model, surface, y, n, **opts)

    def plain(carry, _):
        y, n = carry
        return (advance(y, n), n + 1), None

    def tangent(carry, _):
        y, u, n = carry
        y, u = jax.jvp(lambda yy: advance(yy, n), (y,), (u,))
        return (y, u * phys, n + 1), None

    def period(carry, _):
        y, u, n = carry
        (y, u, n), _ = jax.lax.scan(tangent, (y, u, n), None, length=steps_per_period)
        norm = jnp.sqrt(jnp.sum(metric * u * u))
        return (y, u / norm, n), jnp.log(norm)

    y0 = initial_state(model, surface, layout, "free")
    n0 = jnp.zeros((), jnp.int32)
    (y, n), _ = jax.lax.scan(plain, (y0, n0), None, length=transient * steps_per_period)
    u0 = phys / jnp.sqrt(jnp.sum(metric * phys))
    _, logs = jax.lax.scan(period, (y, u0, n), None, length=periods)
    return logs


_lyapunov_jit = jax.jit(_lyapunov_fn, static_argnums=(2, 3, 4, 5, 6, 7, 8))


def lyapunov(
    params: Params,
    surface: surf.Surface | None = None,
    *,
    dt: float,
    periods: int = 300,
    transient: int = 300,
    mode: str = "smooth",
    impact: str = "reset",
    x64: bool = False,
) -> dict:
    """Largest Lyapunov exponent of the fixed-base motion, from the tangent dynamics (`jax.jvp`
    of each step) renormalised once per drive period, after ``transient`` periods from the free
    oscillation. Returns ``{"exponent_per_s", "exponent_per_period", "log_growth"}`` (the last
    per period, to judge convergence). The tangent lives in the modal (z, v) coordinates, measured
    in the energy metric; the asymptotic exponent does not depend on that choice. Smooth mode by default: the exact
    reset is differentiated along the branch each step takes, without the grazing singularity."""
    if mode not in MODES:
        raise ParameterError("mode", mode, f"one of {', '.join(MODES)}")
    for nm, v in (("periods", periods), ("transient", transient)):
        if int(v) < 1:
            raise ParameterError(nm, v, "at least 1 period")
    surface = surf.flat(0.0) if surface is None else surface
    make_run(params, dt=dt, periods=1.0, window=1.0, mode=mode, impact=impact)  # validates dt against params
    fd = float(np.asarray(params.drive_frequency).ravel()[0])
    spp = max(1, int(round(1.0 / (fd * dt))))
    logs = np.asarray(
        _lyapunov_jit(params, surface, float(dt), int(periods), int(transient), mode, impact, bool(x64), spp),
        dtype=float,
    )
    per_period = float(np.mean(logs))
    return {
        "exponent_per_s": per_period / (spp * dt),
        "exponent_per_period": per_period,
        "log_growth": logs.tolist(),
    }
