"""Fitting parameters to a measured APD curve by Levenberg-Marquardt on forward-mode Jacobians.

`fit_apd` minimises the weighted squared residuals of amplitude and phase over the named
parameter fields, each in log space within bounds. The Jacobian comes from `jax.jacfwd` through
the continued sweep (`afmjax.apd.apd_sweep`): one forward pass per fitted parameter, exact. The
iteration is a plain Levenberg-Marquardt loop in Python around one compiled (residual,
Jacobian) call, so that it can show progress and keep its best point when interrupted (a
compiled solver loop cannot); the linear algebra is a few parameters wide.

Uncertainties: the Gauss-Newton (Laplace) covariance (J^T W J)^-1 at the optimum, scaled by the
reduced chi-square when the noise is estimated from the residuals, mapped from log space to the
values (sigma_x = x sigma_log x). Points next to a jump of the measured curve (where the
amplitude is discontinuous in the parameters, so neither the residual nor its derivative means
anything) are left out and listed.

Adequacy: a Levenberg-Marquardt stop is a stationary point, not necessarily the minimum. A fit
whose residuals look like the noise (`adequacy`: no serial correlation along the height in
either block, and, with the noise given, a chi-square within what that noise allows) has
converged. Where a start stops short of that, further starts follow from points along the
least-determined axis of the fit so far, screened by one forward sweep each. Where two starts
stop at one point (within `AGREE_SIGMAS`) and their residuals fail only in their structure
(serial correlation; with the noise given, their chi-square is within it), that structure is the
model's misfit (two models of one physics always differ a little), not a local minimum: the fit
has converged with a ``misfit`` report, and its sigmas are inflated for the correlated residuals
by the effective number of points, n (1 - r1) / (1 + r1) for a lag-1 correlation r1 (an AR(1)
series). Residuals over a given noise stay a failed fit: the model misses the curve by more
than the noise the user stated.

Determinacy: a value the curve does not pin (its 1-sigma over `UNDETERMINED_LOG` at the
Jacobian of the current point, e.g. the sample's modulus on a curve without repulsive contact)
is held at its value from then on and reported in ``undetermined``, instead of wandered along;
the least determined first, one at a time, so that of two values that trade off one is kept.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .apd import APDCurve, apd_runs, apd_sweep, sweep_periods
from .errors import ParameterError
from .fit_quality import (
    ADEQUACY_Z,
    UNDETERMINED_LOG,
    adequacy,
    agree,
    determined,
    log_covariance,
    misfit,
    structure_only,
)
from .params import NUMERIC_FIELDS, SCALAR_FIELDS, Params

__all__ = [
    "FitResult",
    "adequacy",
    "fit_apd",
    "jump_points",
    "determined",
    "LOG_BOUND",
    "ADEQUACY_Z",
    "UNDETERMINED_LOG",
]

LOG_BOUND = math.log(1e3)  # each fitted value stays within 1e-3 .. 1e3 x its start unless bounds say
JUMP_FACTOR = 8.0  # a step in amplitude this many times the curve's median step is a jump
# further starts are screened along the least-determined direction of the best fit so far, at
# these distances in log space (either way): up to a factor 3 along that axis
SCREEN_STEPS = tuple(math.log(3.0) * s for s in (1 / 3, 2 / 3, 1.0))
MAX_LOG_STEP = math.log(4.0)  # one iteration changes no value by more than 4x (a trust radius)
# the chi-square the Gauss-Newton step still promises: below it the point is within ~0.1 sigma
# of the stationary point along every direction, and further iterations change nothing that
# the uncertainty would show
GN_DECREASE = 0.01
STALL = 1e-3  # a relative fall of the cost that, at an inadequate point, ends a start
DROP_TANGENT_STEPS = 5e7  # steps a sweep from which a held value's tangent is left out


class FitResult(NamedTuple):
    """``values`` {name: fitted value (SI)}, ``sigma`` {name: 1-sigma}, ``correlation`` (p, p),
    ``covariance`` (p, p) of the values, ``residuals`` {'amplitude_m', 'phase_rad'} per kept
    point, ``model`` {'amplitude_m', 'phase_rad'} at every height, ``kept`` bool per point
    (False: next to a jump), ``sigma_amplitude`` [m] and ``sigma_phase`` [rad] used,
    ``chi2`` the weighted sum of squares, ``converged`` (``stationary`` and ``adequate``),
    ``stationary`` (Levenberg-Marquardt found no step that lowers the cost), ``adequate`` (the
    residuals look like the noise, `adequacy`), ``quality`` (`adequacy`'s statistics),
    ``starts`` (starts run), ``attempts`` [{'start', 'values', 'chi2', 'stationary',
    'adequate', 'reasons', 'iterations'}] one per start (chi2 on each start's final weights),
    ``iterations``, ``evaluations`` (forward sweeps: the screened candidates of further
    starts), ``jacobians`` (sweeps with their tangents: each start's point and every trial step),
    ``history`` [{'iteration', 'cost', **values}], ``undetermined`` {name: its 1-sigma in log
    space when it was held} (held at its value, sigma NaN), ``misfit`` None or {'rms_amplitude_m',
    'rms_phase_rad', 'serial_r', 'effective_points', 'points', 'inflation'} where two starts
    agreed on an inadequate point (the sigmas are then inflated by ``inflation``)."""

    values: dict
    sigma: dict
    correlation: np.ndarray
    covariance: np.ndarray
    residuals: dict
    model: dict
    kept: np.ndarray
    sigma_amplitude: float
    sigma_phase: float
    chi2: float
    converged: bool
    stationary: bool
    adequate: bool
    quality: dict
    starts: int
    attempts: list
    iterations: int
    evaluations: int
    jacobians: int
    history: list
    undetermined: dict = {}
    misfit: dict | None = None


def jump_points(amplitude) -> np.ndarray:
    """True for the points next to a jump of the measured amplitude: a step between neighbours
    over `JUMP_FACTOR` times the median step (and over 1 % of the largest amplitude), both
    points of that step."""
    a = np.asarray(amplitude, dtype=float)
    step = np.abs(np.diff(a))
    typical = max(float(np.median(step)), 1e-3 * float(np.max(a)))
    big = step > JUMP_FACTOR * typical
    out = np.zeros(a.size, bool)
    out[:-1] |= big
    out[1:] |= big
    return out


def _check_fields(fit: Sequence[str], params: Params):
    if not fit:
        raise ParameterError("fit", "", "at least one parameter field to fit")
    for name in fit:
        if name not in NUMERIC_FIELDS or name == "base":
            raise ParameterError("fit", name, f"a numeric Params field (not base): {', '.join(NUMERIC_FIELDS)}")
        value = np.asarray(getattr(params, name), dtype=float)
        if name not in SCALAR_FIELDS and value.size != 1:
            raise ParameterError("fit", name, "a scalar field, or a per-mode field of a one-mode lever")
        if not np.all(value > 0):
            raise ParameterError(name, float(value.ravel()[0]), "a start > 0 (fitted in log space)")


def _with(params: Params, fit, values):
    changes = {}
    for i, name in enumerate(fit):
        old = getattr(params, name)
        changes[name] = values[i] if name in SCALAR_FIELDS else jnp.reshape(values[i], np.shape(old))
    return dataclasses.replace(params, **changes)


def fit_apd(
    curve: APDCurve,
    params: Params,
    fit: Sequence[str] = ("E_sample",),
    *,
    dt: float = 1e-9,
    periods: float | None = None,
    window: float = 30.0,
    mode: str = "exact",
    impact: str = "none",
    sigma_amplitude: float | None = None,
    sigma_phase: float | None = None,
    bounds: dict | None = None,
    starts: int = 3,
    max_steps: int = 30,
    tol: float = 1e-6,
    progress: Callable | None = None,
) -> FitResult:
    """Fit the parameter fields ``fit`` of ``params`` to ``curve`` (`afmjax.apd.read_apd_csv`).

    Args:
        curve: the measured curve (SI, afmjax's phase convention, in the order measured).
        params: the instrument; its values of ``fit`` are the start.
        fit: numeric `Params` fields, each fitted in log space (scalars, or per-mode fields of a
            one-mode lever: ``Q``, ``k``, ``f``).
        dt: time step [s].
        periods: drive periods per height (the last ``window`` observed); None: Q of the first
            mode, at least 120 (`afmjax.apd.sweep_periods`: the lever's settling time).
        window: observed periods per height.
        mode: 'exact' or 'smooth'.
        impact: 'none' (contact forces resolved: what the modulus acts through) or 'reset'.
        sigma_amplitude: the amplitude noise [m]; None: estimated from the residuals.
        sigma_phase: the phase noise [rad]; None: estimated from the residuals.
        bounds: {name: (low, high)} in SI (default 1e-3 .. 1e3 x the start).
        starts: at most this many starts: the given one, then, only while no start has
            converged to an adequate fit, the screened candidates of `_candidates` in order
            of their cost; the best fit is kept.
        max_steps: Levenberg-Marquardt iterations per start.
        tol: convergence on the relative change of the cost and of the log values.
        progress: None or ``progress(iteration, cost, values)`` after every accepted step.

    Returns:
        A `FitResult`.
    """
    fit = tuple(fit)
    _check_fields(fit, params)
    periods = sweep_periods(params) if periods is None else periods
    runs = apd_runs(params, dt=dt, periods=periods, window=window, mode=mode, impact=impact)
    kept = ~jump_points(curve.amplitude)
    if kept.sum() <= len(fit):
        raise ParameterError("curve", int(kept.sum()), f"more points than fitted parameters ({len(fit)}) off the jumps")
    start = np.log([float(np.asarray(getattr(params, n)).ravel()[0]) for n in fit])
    lo, hi = start - LOG_BOUND, start + LOG_BOUND
    for i, name in enumerate(fit):
        if bounds and name in bounds:
            b = bounds[name]
            if not (0 < b[0] < b[1]):
                raise ParameterError(f"bounds {name}", b, "(low, high) with 0 < low < high")
            lo[i], hi[i] = math.log(b[0]), math.log(b[1])
    data = (
        jnp.asarray(curve.height),
        jnp.asarray(curve.amplitude),
        jnp.asarray(curve.phase),
        jnp.asarray(kept),
    )

    # the values the curve determines, over every pass and start: one it does not is held
    hold = {"free": np.ones(len(fit), bool), "sigma": {}}

    # a held value's tangent costs about a sweep, and leaving it out a new compilation (~3 s):
    # left out where a sweep is long (measured on a 111-point curve of 1.2e8 steps a sweep: 85 ->
    # 55 s; on a 100-point one of 2.1e7, 9.4 -> 10.2 s)
    drop = len(curve.height) * (runs.settle.n_steps + runs.observe.n_steps) > DROP_TANGENT_STEPS

    swept = {}  # the last sweeps, unweighted, by point: a re-weighted pass starts where one ended

    def evaluate(theta, weights, jacobian=True):
        free = tuple(int(i) for i in np.flatnonzero(hold["free"])) if drop else tuple(range(len(fit)))
        at, tangents = np.asarray(theta, dtype=np.float64).tobytes(), free or (0,)
        hit = swept.get((at, tangents)) or (None if jacobian else swept.get((at, None)))
        if hit is None:
            if jacobian:
                out = _evaluate(jnp.asarray(theta), params, *data, fit=fit, runs=runs, free=tangents)
                counter["jacobians"] = counter.get("jacobians", 0) + 1
            else:
                out = (None, *_residuals(jnp.asarray(theta), params, *data, fit=fit, runs=runs))
            hit = tuple(None if x is None else np.asarray(x, dtype=float) for x in out)
            if len(swept) >= 4:
                swept.pop(next(iter(swept)))
            swept[(at, tangents if jacobian else None)] = hit
        return _weighted(hit, kept, np.asarray(weights, dtype=float))

    sa = sigma_amplitude if sigma_amplitude is not None else 0.5e-9  # a first guess, re-estimated
    sp = sigma_phase if sigma_phase is not None else math.radians(0.5)
    for name, s in (("sigma_amplitude", sa), ("sigma_phase", sp)):
        if not (math.isfinite(s) and s > 0):
            raise ParameterError(name, s, "a noise level > 0")
    estimate = sigma_amplitude is None or sigma_phase is None
    if not (isinstance(starts, int) and starts >= 1):
        raise ParameterError("starts", starts, "at least 1 starting point")
    counter = {"evaluations": 0}
    attempts = []
    w0 = np.array([1.0 / sa, 1.0 / sp])

    def judge(ra, rp, w):  # the residuals like the noise they are weighted by
        return adequacy(ra[kept], rp[kept], 1 / w[0], 1 / w[1], len(fit), noise_given=not estimate)["adequate"]

    lm = dict(lo=lo, hi=hi, max_steps=max_steps, tol=tol, progress=progress, fit=fit, counter=counter, judge=judge)

    def one(theta0):
        out = _levenberg_marquardt(evaluate, theta0, w0, hold=hold, **lm)
        sigmas = (sa, sp)
        if estimate:  # re-weight by the residuals' own scatter, then polish from there
            ra, rp = out["ra"][kept], out["rp"][kept]
            # each block's RMS over its half of the degrees of freedom
            half = max(2 * int(kept.sum()) - len(fit), 1) / 2
            sigmas = (
                sigma_amplitude or max(float(np.sqrt(np.sum(ra**2) / half)), 1e-15),
                sigma_phase or max(float(np.sqrt(np.sum(rp**2) / half)), 1e-12),
            )
            weights = 1.0 / np.asarray(sigmas)
            out = _levenberg_marquardt(evaluate, out["theta"], weights, hold=hold, **lm)
        out["sigmas"] = sigmas
        ra, rp = out["ra"][kept], out["rp"][kept]
        out["quality"] = adequacy(ra, rp, *sigmas, len(fit), noise_given=not estimate)
        # starts are ranked on the start's weights: estimated noise differs from start to start
        out["rank"] = (
            not (out["converged"] and out["quality"]["adequate"]),
            float(np.sum((ra * w0[0]) ** 2 + (rp * w0[1]) ** 2)),
        )
        attempts.append(
            {
                "start": dict(zip(fit, np.exp(theta0).tolist(), strict=True)),
                "values": dict(zip(fit, np.exp(out["theta"]).tolist(), strict=True)),
                "chi2": out["cost"],
                "stationary": bool(out["converged"]),
                "adequate": bool(out["quality"]["adequate"]),
                "reasons": list(out["quality"]["reasons"]),
                "iterations": int(out["iterations"]),
            }
        )
        return out

    best = one(start)
    tried, queue, found = 1, [], None
    while tried < starts and best["rank"][0] and hold["free"].any():
        if not queue:
            queue = _candidates(best, lo, hi, evaluate, w0, counter, hold["free"])
        if not queue:
            break
        out = one(queue.pop(0))
        tried += 1
        if out["rank"] < best["rank"]:
            best, out = out, best
        # two stationary starts at one point: the residuals' structure is the model's, not a
        # local minimum's (a further start would find that point again)
        if structure_only(best) and out["converged"] and agree(best, out, hold["free"], kept, not estimate):
            found = misfit(best, kept, not estimate)
            break
    undetermined = {fit[i]: sd for i, sd in hold["sigma"].items()}
    return _result(
        best,
        fit,
        kept,
        counter["evaluations"],
        counter.get("jacobians", 0),
        attempts,
        hold["free"],
        undetermined,
        found,
    )


def _raw(theta, params, heights, amplitude, phase, fit, runs):
    # the sweep starts from the free oscillation of the parameters at theta, not of the start: Q,
    # f and the drive set it, and a start's ring-down would otherwise bias the first heights
    amp, ph = apd_sweep(_with(params, fit, jnp.exp(theta)), heights, runs)
    dphi = jnp.angle(jnp.exp(1j * (ph - phase)))  # wrapped to (-pi, pi]
    return amp - amplitude, dphi, amp, ph


@functools.partial(jax.jit, static_argnames=("fit", "runs"))
def _residuals(theta, params, heights, amplitude, phase, mask, *, fit, runs):
    """`_evaluate` without the Jacobian: one forward sweep, for trial steps."""
    return _raw(theta, params, heights, amplitude, phase, fit, runs)


def _weighted(swept, mask, weights):
    """(residual vector, its Jacobian or None, ra, rp, amp, ph) from a sweep's unweighted parts
    (Jacobian or None, ra, rp, amp, ph): amplitude then phase, each over its noise (``weights``
    (1 / sigma_amplitude, 1 / sigma_phase)), the left-out points 0. On the host in float64, so
    that one sweep serves every weighting alike."""
    jac, ra, rp, amp, ph = swept
    rows = np.repeat(weights, ra.shape[0]) * np.concatenate([mask, mask])
    r = np.concatenate([ra, rp]) * rows
    return r, None if jac is None else jac * rows[:, None], ra, rp, amp, ph


@functools.partial(jax.jit, static_argnames=("fit", "runs", "free"))
def _evaluate(theta, params, heights, amplitude, phase, mask, *, fit, runs, free):
    """(the Jacobian of the amplitude then phase residuals in the log values ``theta``, the left-out
    points' rows 0; the raw amplitude and phase residuals; the model's amplitude and phase) at
    ``theta``, unweighted (`_weighted` weighs them); the Jacobian's columns of the values not in
    ``free`` (indices; held) are zero, their tangents not swept (each costs about a sweep).
    Compiled once per fitted fields, free set, runs and curve shape, so that fits of curves
    alike share it."""
    idx = jnp.asarray(free)

    def res(t_free):
        ra, rp, amp, ph = _raw(theta.at[idx].set(t_free), params, heights, amplitude, phase, fit, runs)
        r = jnp.concatenate([jnp.where(mask, ra, 0.0), jnp.where(mask, rp, 0.0)])
        return r, (ra, rp, amp, ph)

    # one forward pass with a tangent per free value
    jac_free, (ra, rp, amp, ph) = jax.jacfwd(res, has_aux=True)(theta[idx])
    jac = jnp.zeros((jac_free.shape[0], theta.shape[0]), jac_free.dtype).at[:, idx].set(jac_free)
    return jac, ra, rp, amp, ph


def _candidates(best, lo, hi, evaluate, weights, counter, free=None) -> list:
    """Starts for a fit that stopped short of an adequate minimum: points along the axis of the
    best fit's covariance with the largest spread in log space (the direction the curve pins
    least, where a curved valley or a barrier leaves another minimum), at `SCREEN_STEPS` either
    way within the bounds, each screened by one forward sweep; returned lowest cost first."""
    J = best["J"]
    idx = np.flatnonzero(np.ones(J.shape[1], bool) if free is None else free)  # held values stay
    try:
        w, v = np.linalg.eigh(np.linalg.pinv(J[:, idx].T @ J[:, idx]))
    except np.linalg.LinAlgError:
        return []
    axis = np.zeros(J.shape[1])
    axis[idx] = v[:, int(np.argmax(w))]
    scored = []
    for step in SCREEN_STEPS:
        for sign in (-1.0, 1.0):
            theta = np.clip(best["theta"] + sign * step * axis, lo, hi)
            r = np.asarray(evaluate(jnp.asarray(theta), jnp.asarray(weights), jacobian=False)[0], dtype=float)
            counter["evaluations"] += 1
            if np.all(np.isfinite(r)):
                scored.append((float(r @ r), theta))
    scored.sort(key=lambda c: c[0])
    return [theta for _, theta in scored]


def _levenberg_marquardt(evaluate, theta, weights, *, lo, hi, max_steps, tol, progress, fit, counter, judge, hold):
    """Levenberg-Marquardt from ``theta`` (log values) within [lo, hi]: the damped normal
    equations (J^T J + lam diag(J^T J)) d = -J^T r, lam divided by 3 after an accepted step and
    multiplied by 4 after a rejected one, no value changed by more than `MAX_LOG_STEP` at once,
    over the values ``hold['free']`` marks (each Jacobian's `determined` clears the values it
    finds undetermined there, their sigma into ``hold['sigma']``; held values stay put).
    Stops at a stationary point, or where the cost falls by under `STALL` of itself while
    ``judge(ra, rp, weights)`` finds the residuals unlike the noise (a crawl along a valley that
    would end at the same inadequate point, measured: from 266.4 to 266.3 in 5 iterations).
    Returns the best point seen with its parts."""
    w = np.asarray(weights, dtype=float)
    r, J, ra, rp, amp, ph = (np.asarray(x, dtype=float) for x in evaluate(theta, w))
    cost = float(r @ r)
    lam, converged, history = 1e-3, False, []
    it = 0

    def held_here(J):
        hold["free"], dropped = determined(J, hold["free"])
        hold["sigma"] |= dropped
        return np.flatnonzero(hold["free"])

    f = held_here(J)
    for it in range(1, max_steps + 1):
        if not f.size:  # the curve determines none of the values: nothing to fit
            converged = True
            it -= 1
            break
        A = J.T @ J
        g = J.T @ r
        Af, gf = A[np.ix_(f, f)], g[f]
        try:  # what the undamped Gauss-Newton step promises; within GN_DECREASE: done
            promised = float(gf @ np.linalg.solve(Af, gf))
        except np.linalg.LinAlgError:
            promised = np.inf
        if promised < GN_DECREASE:
            converged = True
            it -= 1
            break
        accepted = False
        for _ in range(12):
            step = np.zeros_like(theta)
            step[f] = np.linalg.solve(Af + lam * np.diag(np.maximum(np.diag(Af), 1e-12)), -gf)
            step *= min(1.0, MAX_LOG_STEP / max(float(np.max(np.abs(step))), 1e-300))
            trial = np.clip(theta + step, lo, hi)
            taken = trial - theta
            # the decrease the linear model predicts: below the tolerance, no step is worth a sweep
            predicted = -(2.0 * g @ taken + taken @ A @ taken)
            if predicted <= tol * cost:
                break
            # a trial is swept with its tangents: most trials are accepted, and an accepted one's
            # Jacobian is then at hand (one call an iteration, and one compiled function, not two:
            # a forward sweep alone is ~2.6x cheaper than one with two tangents, its compilation ~3 s)
            at_trial = tuple(np.asarray(x, dtype=float) for x in evaluate(trial, w))
            new = float(at_trial[0] @ at_trial[0])
            if np.isfinite(new) and new < cost:
                accepted = True
                break
            lam *= 4.0
        if not accepted:
            # at a minimum (the model predicts no decrease), or no step lowers the cost: a minimum
            # within the sweep's precision
            converged = True
            break
        change = (cost - new) / max(cost, 1e-300)
        moved = float(np.max(np.abs(trial - theta)))
        theta, cost = trial, new
        r, J, ra, rp, amp, ph = at_trial
        f = held_here(J)
        lam = max(lam / 3.0, 1e-9)
        values = dict(zip(fit, np.exp(theta).tolist(), strict=True))
        history.append({"iteration": it, "cost": cost} | values)
        if progress is not None:
            progress(it, cost, values)
        if change < tol or moved < tol or (change < STALL and not judge(ra, rp, weights)):
            converged = True
            break
    return dict(
        theta=theta,
        cost=cost,
        J=J,
        r=r,
        ra=ra,
        rp=rp,
        amp=amp,
        ph=ph,
        converged=converged,
        iterations=it,
        history=history,
        weights=np.asarray(weights),
    )


def _result(out, fit, kept, evaluations, jacobians, attempts, free, undetermined, found) -> FitResult:
    values = np.exp(out["theta"])
    cov_log = log_covariance(out["J"], free)
    if found is not None:  # the misfit: the residuals' correlation and excess over the noise
        cov_log = cov_log * found["inflation"] ** 2
    cov = cov_log * np.outer(values, values)
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    sa, sp = out["sigmas"]
    return FitResult(
        values=dict(zip(fit, values.tolist(), strict=True)),
        sigma=dict(zip(fit, sd.tolist(), strict=True)),
        correlation=corr,
        covariance=cov,
        residuals={"amplitude_m": out["ra"][kept], "phase_rad": out["rp"][kept]},
        model={"amplitude_m": out["amp"], "phase_rad": out["ph"]},
        kept=kept,
        sigma_amplitude=float(sa),
        sigma_phase=float(sp),
        chi2=float(out["cost"]),
        converged=bool(out["converged"] and (out["quality"]["adequate"] or found is not None) and free.any()),
        stationary=bool(out["converged"]),
        adequate=bool(out["quality"]["adequate"]),
        quality=out["quality"],
        starts=len(attempts),
        attempts=attempts,
        iterations=int(out["iterations"]),
        evaluations=int(evaluations),
        jacobians=int(jacobians),
        history=out["history"],
        undetermined=undetermined,
        misfit=found,
    )
