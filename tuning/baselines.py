"""Baseline tuners on the exact model: Ziegler-Nichols, the dissertation's manual variant, SIMC
and the best grid point.

All work on a prepared exact-mode problem. The test disturbance is the calibration step (5 nm at
a quarter of a run of at least 600 periods) whatever surfaces are tuned for. Loop traces are sampled once per drive
period (records at the same drive phase), so that the lock-in's 2w ripple does not pose as an
oscillation.

- `zn`: Ku, Tu by `tuning.zn.ultimate_gain` on the P-only loop (the bracket found by doubling
  Kp), then Ziegler and Nichols' PI or PID rule.
- `zn_thesis`: section 4.1 of the seed, steps 1-5: Kp to the sustained oscillation, halve it,
  raise Ki (doubling) until the offset is corrected within the run, raise Kd (PID forms) while
  the error improves.
- `simc`: a first-order-plus-dead-time model identified from the open-loop amplitude response to
  the edge (gain, and the 28 % / 63 % times: tau = 1.5 (t63 - t28), theta = t63 - tau), then
  Skogestad's SIMC PI rule with tau_c = theta: Kc = tau / (K (tau_c + theta)),
  tau_I = min(tau, 4 (tau_c + theta)).
- `grid_best`: the lowest robust objective of a log-spaced sweep.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

import afmjax as aj
from afmjax.engage import moved_to

from .calibration import calibration_surface
from .problem import Prepared, start_heights
from .sweep import log_grid, objectives
from .zn import decay_ratio, half_cycles, ultimate_gain, zn_rules

__all__ = ["zn", "zn_thesis", "simc", "grid_best", "disturbance_trace", "step_run_steps"]

STEP_NM = 5.0  # the calibration step's height
# The step experiments last at least this many drive periods, whatever the tracking horizon: the
# P-only loop of `tapping` near Ku oscillates with Tu ~ 74 periods, and the detector needs three
# cycles after the step (at 300 periods it saw two and bracketed Ku at 2000 instead of 31). Tu
# scales with the amplitude's time constant 2Q/w (Q/pi periods), so a cantilever of higher Q
# needs proportionally more: 6 Q_1 periods, the same 600 at `tapping`'s Q of 100.
MIN_STEP_PERIODS = 600.0
STEP_PERIODS_PER_Q = 6.0
_STEP_TEXT = "max(periods, 600, 6 Q_1)"


def _step_periods(prep: Prepared) -> float:
    q = float(np.asarray(prep.params.Q)[0])
    return max(float(prep.problem.periods), MIN_STEP_PERIODS, STEP_PERIODS_PER_Q * q)


def step_run_steps(prep: Prepared) -> int:
    """Steps of one step-response experiment of the ZN-type baselines (one trajectory each)."""
    f_drive = float(np.asarray(prep.params.drive_frequency)[0])
    return int(round(_step_periods(prep) / (f_drive * prep.problem.dt)))


def _step_surface(prep: Prepared):
    f_drive = float(np.asarray(prep.params.drive_frequency)[0])
    length = prep.problem.scan_speed * _step_periods(prep) / f_drive
    return calibration_surface("step", length, prep.problem.scan_speed), 0.25 * length / prep.problem.scan_speed


_TRACES: dict = {}  # id(prep) -> (prep, trace, setpoint): ZN, its variant and SIMC share one compilation


def disturbance_trace(prep: Prepared):
    """``trace(kp, ki=0, kd=0) -> (t [s], e [nm])``: the loop's error A_r - A once per drive period
    over the calibration step from the engaged state; and A_r [nm]. Built (and compiled) once per
    prepared problem."""
    hit = _TRACES.get(id(prep))
    if hit is not None and hit[0] is prep:
        return hit[1], hit[2]
    if len(_TRACES) >= 4:
        _TRACES.pop(next(iter(_TRACES)))
    trace, setpoint = _disturbance_trace(prep)
    _TRACES[id(prep)] = (prep, trace, setpoint)
    return trace, setpoint


def _disturbance_trace(prep: Prepared):
    params, problem = prep.params, prep.problem
    f_drive = float(np.asarray(params.drive_frequency)[0])
    per_period = max(1, int(round(1.0 / (f_drive * problem.dt))))
    periods = _step_periods(prep)
    run = aj.make_run(
        params,
        dt=problem.dt,
        periods=periods,
        window=periods,
        mode=prep.mode,
        impact=prep.run.impact,
        loop=prep.spec,
        records=int(periods),
        chunk=per_period,
    )
    surface, _ = _step_surface(prep)
    a_free = float(prep.control.free_amplitude) or float(np.asarray(params.drive_amplitude)[0])  # Q-control: kept A_f
    setpoint = float(prep.control.setpoint) * a_free / aj.units.LENGTH

    # from the engaged state at the step's own start (0), whatever the problem's first surface
    # starts on: the lever's ZN-PI, not one specimen's. The P-only impacting loop is irregular
    # well below Ku, and its detector reads a 0.3 nm shift of the start as another Ku (measured
    # on a measured image's first line: Ku 403 against 34 at its start height of -0.33 nm)
    initial = prep.initial[0]
    first = start_heights(prep)[0]
    if first != 0.0:
        initial = moved_to(initial, params, prep.run, -first)

    @jax.jit
    def estimate(kp, ki, kd):
        control = dataclasses.replace(prep.control, kp=kp, ki=ki, kd=kd)
        return aj.simulate(params, surface, run, initial=initial, control=control).trace.estimate

    n = run.n_steps // run.record_every
    t = np.arange(1, n + 1) * run.record_every * problem.dt

    def trace(kp, ki=0.0, kd=0.0):
        # Python scalars for every gain: a NumPy scalar (the bisection's midpoints) would be a
        # strongly typed argument and compile the same run a second time (~2 s)
        return t, setpoint - np.asarray(estimate(float(kp), float(ki), float(kd)), dtype=float)

    return trace, setpoint


def _p_only(prep):
    trace, setpoint = disturbance_trace(prep)
    _, t_step = _step_surface(prep)

    def error(kp):
        t, e = trace(kp)
        keep = t > t_step  # the response to the step
        return t[keep], e[keep]

    return error, trace, setpoint


def _bracket(error, min_amplitude):
    hi = 1.0
    while hi < 1e4:
        e = error(hi)[1]
        if decay_ratio(e, min_amplitude=min_amplitude) >= 1.0:
            return hi / 2.0, hi
        if half_cycles(e) < 6 and np.ptp(e[-len(e) // 3 :]) > 20 * min_amplitude:
            # still swinging by > 20 % of A_r at the end, too slowly to count cycles: the step
            # experiment is too short for this loop, and going on would bracket nonsense
            raise aj.ParameterError(
                "periods",
                _STEP_TEXT,
                f"a step experiment long enough to see the P-only oscillation at Kp = {hi:g} (too few cycles)",
            )
        hi *= 2.0
    raise aj.ParameterError("kp", hi, "a P-only loop that oscillates below Kp = 1e4 (none found)")


def _ultimate(prep):
    error, trace, setpoint = _p_only(prep)
    floor = 0.01 * setpoint  # oscillations below 1 % of A_r are the impacts' noise, not the loop's
    lo, hi = _bracket(error, floor)
    ult = ultimate_gain(lambda kp: error(kp), lo, hi, rel_tol=0.05, min_amplitude=floor)
    return ult, trace, setpoint


def zn(prep: Prepared, form: str = "pi", *, ultimate=None) -> dict:
    """Ziegler-Nichols ultimate-gain tuning, automated: {'gains', 'ku', 'tu_s', 'evaluations'}.
    ``ultimate``: a `tuning.zn.Ultimate` found before on the same problem (skips the search)."""
    ult = ultimate or _ultimate(prep)[0]
    rules = zn_rules(ult.ku, ult.tu)
    gains = rules["pid" if form in ("pid", "piid") else "pi"]
    return {
        "gains": gains,
        "ku": ult.ku,
        "tu_s": ult.tu,
        "evaluations": 0 if ultimate else ult.evaluations,
        "ultimate": ult,
    }


def zn_thesis(prep: Prepared, form: str = "pi", *, ultimate=None) -> dict:
    """The dissertation's manual variant (seed section 4.1, steps 1-5), automated (``ultimate``:
    as for `zn`; steps 1-2 are the same search)."""
    trace, setpoint = disturbance_trace(prep)
    ult = ultimate or _ultimate(prep)[0]
    n = 0 if ultimate else ult.evaluations
    kp = 0.5 * ult.ku  # step 3: about half the sustained-oscillation gain
    # step 4: raise Ki until the offset is corrected within the run: the last fifth's mean error
    # below a tenth of the P-only loop's offset, without a sustained oscillation
    t, e = trace(kp)
    offset = abs(e[int(0.8 * len(e)) :].mean())
    ki = 1.0
    while ki < 1e7:
        t, e = trace(kp, ki)
        n += 1
        late = e[int(0.8 * len(e)) :]
        if abs(late.mean()) < 0.1 * offset and decay_ratio(e, min_amplitude=0.01 * setpoint) < 1.0:
            break
        ki *= 2.0
    kd = 0.0
    if form in ("pid", "piid"):  # step 5: raise Kd while the error keeps improving
        best = float(np.sum(trace(kp, ki)[1] ** 2))
        candidate = 1e-8
        while candidate < 1e-3:
            err = float(np.sum(trace(kp, ki, candidate)[1] ** 2))
            n += 1
            if not err < best:
                break
            best, kd, candidate = err, candidate, candidate * 2.0
    gains = {"kp": kp, "ki": ki} | ({"kd": kd} if form in ("pid", "piid") else {})
    return {"gains": gains, "ku": ult.ku, "tu_s": ult.tu, "evaluations": n, "ultimate": ult}


def simc(prep: Prepared, form: str = "pi") -> dict:
    """SIMC PI from a first-order-plus-dead-time fit of the open-loop response to the edge."""
    trace, setpoint = disturbance_trace(prep)
    t, e = trace(0.0)  # no feedback: the base stays at the engaged height
    _, step_at = _step_surface(prep)
    dh = STEP_NM
    amplitude = setpoint - e
    before = amplitude[t < step_at]
    a0 = before[-max(1, len(before) // 5) :].mean() if before.size else amplitude[0]
    after_t, after_a = t[t >= step_at] - step_at, amplitude[t >= step_at]
    a_end = after_a[-max(1, len(after_a) // 10) :].mean()
    gain = (a_end - a0) / (-dh)  # amplitude per nm of base (a sample rise is a base drop)
    frac = (after_a - a0) / (a_end - a0)
    t28 = after_t[np.argmax(frac >= 0.283)]
    t63 = after_t[np.argmax(frac >= 0.632)]
    tau = max(1.5 * (t63 - t28), prep.problem.dt)
    theta = max(t63 - tau, prep.problem.dt)
    tau_c = theta
    kc = tau / (gain * (tau_c + theta))
    tau_i = min(tau, 4.0 * (tau_c + theta))
    return {
        "gains": {"kp": float(kc), "ki": float(kc / tau_i)},
        "model": {"gain": float(gain), "tau_s": float(tau), "theta_s": float(theta)},
        "evaluations": 1,
    }


def grid_best(
    prep: Prepared,
    *,
    kp=(0.1, 30.0),
    ki=(1e3, 1e6),
    n: int = 16,
    chunk: int = 64,
    out=None,
    progress: bool = True,
    robust: str = "mean",
) -> dict:
    """The best point of an n x n log grid over (kp, ki) by the robust exact objective (with an
    envelope, `tuning.objective.objective`'s mean over the problem and the envelope's corner, the
    corner's sweep kept in ``out``/envelope)."""
    names, values = log_grid(kp=(*kp, n), ki=(*ki, n))
    objective, metrics, _ = objectives(prep, names, values, robust=robust, chunk=chunk, out=out, progress=progress)
    best = int(np.argmin(objective))
    return {
        "gains": dict(zip(names, values[best].tolist(), strict=True)),
        "evaluations": int(values.shape[0]),
        "grid": {"names": list(names), "values": values, "objective": objective, "metrics": metrics},
    }
