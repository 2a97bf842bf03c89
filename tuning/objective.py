"""Objectives over a prepared problem: every calibration surface at once under vmap.

`loop_sums` and `loop_metrics` read one run's closed-loop window sums (differentiable);
`surface_metrics(prep, control)` runs the tracking runs and returns, per surface, the closed-loop
metrics (`METRICS`); `objective(prep, names, values, ...)` turns gain values into one number:
the integrated squared amplitude error (ISE, nm^2 s) plus optional weights on topography RMSE,
peak force and probe loss, robust over the surfaces as their mean or worst case.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import afmjax as aj

from .problem import JUDGED_FROM, Prepared, engaged_initial, is_block, line_shift_of, q_floor_of

__all__ = [
    "Budget",
    "as_budget",
    "budget_at",
    "over_budget",
    "METRICS",
    "INSTRUMENT",
    "BOUNDS",
    "log_bounds",
    "with_gains",
    "configure",
    "configured",
    "loop_sums",
    "loop_metrics",
    "sums_metrics",
    "SAMPLE_METRICS",
    "surface_metrics",
    "over_envelope",
    "combine",
    "combine_runs",
    "objective",
    "run_scores",
]

METRICS = (
    "ise_nm2_s",
    "topography_rmse_nm",
    "probe_loss_fraction",
    "peak_force_nN",
    "late_error_std_nm",
    "dissipation_aJ_per_period",
    "impact_rate",
    "impulse_per_tap_fNs",
)
# what the sample feels (`SAMPLE_METRICS`): the energy it takes from the tip per drive period (the
# reset law's (1 - r^2) m_eff s^2 / 2 per impact, the contact forces' work where they are resolved),
# the fraction of periods with an impact, and the mean impulse (1 + r) m_eff s of one impact
SAMPLE_METRICS = METRICS[5:]
# tunable settings of the instrument rather than of the loop: Q-control's effective Q_1 (the drive
# rescaled so that A_f and A_r stay the problem's, `afmjax.q_controlled`)
INSTRUMENT = ("q_effective",)
# where the tuners may go (SI; tuned in log space, so positive): wide enough for any loop that
# tracks, narrow enough to stay an AFM. A Q_eff below 2 is no longer a resonator (critical damping
# is Q = 0.5), and a lock-in corner above 100 kHz passes the 2 w_d ripple of a 285 kHz drive.
BOUNDS = {
    "kp": (1e-3, 1e3),
    "ki": (1.0, 1e8),
    "kii": (1.0, 1e14),
    "kd": (1e-12, 1e-3),
    "lockin_bandwidth": (1e3, 1e5),
    "derivative_tau": (1e-9, 1e-3),
    "q_effective": (2.0, 1e3),
    # feedforward: the ILC contracts for 0 < L < 2 only; a lead of at most a millisecond (several
    # amplitude time constants); a profile filter from 10 Hz to 1 MHz
    "ff_gain": (1e-3, 2.0),
    "ff_lead": (1e-8, 1e-3),
    "ff_bandwidth": (10.0, 1e6),
    # self-retuning gains (`afmjax.adaptation`): the tall set within the flat set's bounds; the
    # schedule's midpoint from 0.1 nm (below it every line is "tall") to 100 nm
    "kp_tall": (1e-3, 1e3),
    "ki_tall": (1.0, 1e8),
    "ff_gain_tall": (1e-3, 2.0),
    "adapt_height": (1e-10, 1e-7),
}


def log_bounds(names):
    """(lower, upper) arrays of natural-log bounds of the settings ``names`` (`BOUNDS`; a setting
    not listed is unbounded)."""
    lo = [np.log(BOUNDS[n][0]) if n in BOUNDS else -np.inf for n in names]
    hi = [np.log(BOUNDS[n][1]) if n in BOUNDS else np.inf for n in names]
    return np.asarray(lo), np.asarray(hi)


def with_gains(control, names, values):
    """``control`` with the fields ``names`` set to ``values`` (traced values welcome)."""
    return dataclasses.replace(control, **{n: values[i] for i, n in enumerate(names)})


def configure(prep: Prepared, names, values):
    """(params, control) of ``prep`` with the settings ``names`` = ``values`` (SI; traced values
    welcome): `afmjax.Control` fields, and `INSTRUMENT` settings ('q_effective', applied to the
    problem's instrument before Q-control, ``prep.plain``, and held at the drive limit's floor,
    `tuning.problem.q_floor_of`)."""
    loop = [n for n in names if n not in INSTRUMENT]
    fields = {f.name for f in dataclasses.fields(aj.Control)}
    for n in loop:
        if n not in fields:
            raise aj.ParameterError("tuned setting", n, f"a field of afmjax.Control or {', '.join(INSTRUMENT)}")
    control = with_gains(prep.control, loop, [values[names.index(n)] for n in loop])
    params = prep.params
    if "q_effective" in names:
        plain = prep.plain if prep.plain is not None else prep.params
        # a request below the drive limit's floor gets the floor: the drive saturates
        q = jnp.maximum(values[names.index("q_effective")], q_floor_of(prep.problem))
        params = aj.q_controlled(plain, q, drive_limit=None)
        control = dataclasses.replace(control, free_amplitude=jnp.asarray(plain.drive_amplitude)[0])
    return params, control


def configured(prep: Prepared, names, values) -> tuple[Prepared, object]:
    """(``prep`` on the instrument, control) with the settings ``names`` = ``values`` (SI; traced
    values welcome), as `configure`; a tuned `INSTRUMENT` setting also re-engages the runs on that
    instrument (`tuning.problem.engaged_initial`: one engaging trajectory per evaluation, ~6 % of
    the default problem's work), so that a candidate is selected from the state it is judged from."""
    params, control = configure(prep, names, values)
    if not any(n in INSTRUMENT for n in names):
        return prep._replace(params=params), control
    template = dataclasses.replace(prep.control, free_amplitude=control.free_amplitude)
    return prep._replace(params=params, initial=engaged_initial(prep, params, template)), control


def loop_sums(result: aj.Result, params: aj.Params):
    """(ISE [nm^2 s], sum of squared topography error [nm^2], steps with the probe lost, steps,
    dissipated energy [aJ], impacts, sum of their approach speeds [nm/us], peak force [nN]) of one
    run's window: sums (and, last, a maximum), so that segments of a run add up."""
    return window_sums(result.acc, params)


def window_sums(acc, params: aj.Params):
    """`loop_sums` from a run's packed window sums ``acc`` (`afmjax.Result.acc`)."""
    w = aj.reductions.Acc.of(acc, params.n_modes, params.n_tones).unpack(acc)
    loop = w.loop
    return jnp.stack(
        [loop.ise * aj.units.TIME, loop.topo_sq, loop.probe_lost, w.count, w.sample_loss, w.impacts, w.sum_speed]
        + [w.max_force]
    )


N_ADDED = 7  # the leading sums of `loop_sums` that add over segments (the last is a maximum)


def sums_metrics(sums, params: aj.Params, dt):
    """(ISE [nm^2 s], topography RMSE [nm], probe-loss fraction, peak force [nN]) and the
    `SAMPLE_METRICS` (dissipation per drive period [aJ], impacts per period, impulse per impact
    [fN s]) from the `loop_sums` ``sums`` of a run with time step ``dt`` [s]."""
    ise, topo_sq, lost, count, dissipated, impacts, speed, force = (sums[i] for i in range(8))
    periods = count * dt * jnp.min(jnp.asarray(params.drive_frequency))
    impulse = aj.contact.impulse_fn_s(params, speed)
    per_tap = jnp.where(impacts > 0, impulse / jnp.maximum(impacts, 1.0), 0.0)
    loop = (ise, jnp.sqrt(topo_sq / count), lost / count, force)
    return loop, (dissipated / periods, impacts / periods, per_tap)


def loop_metrics(result: aj.Result, params: aj.Params):
    """(ISE [nm^2 s], topography RMSE [nm], probe-loss fraction, peak force [nN]) of one run's
    window, as jax scalars (differentiable where the run is); `sums_metrics` adds what the
    sample feels."""
    return sums_metrics(loop_sums(result, params), params, result.model.dt * aj.units.TIME)[0]


def _truncated_run(prep: Prepared, params, control, surface, y0, truncate: float, key=None):
    """The tracking run as segments of ``truncate`` periods, the state passed on between them with
    its gradient stopped (truncated backpropagation: the forward values are the whole run's)."""
    n_seg = int(round(prep.problem.periods / truncate))
    if n_seg < 1 or abs(n_seg * truncate - prep.problem.periods) > 1e-6 * prep.problem.periods:
        raise aj.ParameterError("truncate", truncate, f"a divisor of the run's {prep.problem.periods} periods")
    run = aj.make_run(
        params,
        dt=prep.run.dt,
        periods=truncate,
        window=truncate,
        mode=prep.mode,
        impact=prep.run.impact,
        loop=prep.spec,
        records=1,
        observe="loop",
        noise=prep.run.noise,
    )
    seg_time = run.n_steps * run.dt

    def segment(carry, k):
        y, sums = carry
        moved = dataclasses.replace(surface, x_start=surface.x_start + surface.scan_speed * seg_time * k)
        seg_key = None if key is None else jax.random.fold_in(key, k.astype(jnp.int32))  # a stream per segment
        result = aj.simulate(params, moved, run, initial=jax.lax.stop_gradient(y), control=control, key=seg_key)
        s = loop_sums(result, params)
        sums = jnp.concatenate([sums[:N_ADDED] + s[:N_ADDED], jnp.maximum(sums[N_ADDED:], s[N_ADDED:])])
        return (result.state, sums), result.trace.estimate[-1]

    zero = aj.batching.batched_like(jnp.zeros(N_ADDED + 1, y0.dtype), y0)
    (_, sums), estimate = jax.lax.scan(segment, (y0, zero), jnp.arange(n_seg, dtype=y0.dtype))
    late = estimate[-max(2, n_seg // 5) :]
    return _metrics_row(sums, params, prep.run.dt, late)


def _lines_row(prep: Prepared, params, control, surface, y0, key=None):
    """One surface's `METRICS` over ``prep.problem.lines`` lines in order (`afmjax.raster`):
    line k is ``surface`` with its features moved k `tuning.problem.line_shift_of` along the
    line (a block of measured lines, `tuning.problem.is_block`, as it is: each line its own
    row); the sums are those of every scan (trace and retrace) from line `JUDGED_FROM` on, the
    late spread that of the last scan."""
    n = prep.problem.lines
    if is_block(surface):
        lines = surface
    else:
        shift = line_shift_of(prep.problem)
        k = jnp.arange(n, dtype=jnp.asarray(surface.x_start).dtype)
        lines = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a), (n,) + jnp.shape(a)), surface)
        lines = dataclasses.replace(lines, x_start=surface.x_start - shift * k)
    r = aj.raster(params, lines, prep.run, y0, control, key=key)
    per_scan = jax.vmap(lambda acc: window_sums(acc, params))(r.acc)
    judged = per_scan[2 * JUDGED_FROM :]
    sums = jnp.concatenate([jnp.sum(judged[:, :N_ADDED], axis=0), jnp.max(judged[:, N_ADDED:], axis=0)])
    estimate = r.trace.estimate[-1]
    late = estimate[-max(2, estimate.shape[0] // 5) :]
    return _metrics_row(sums, params, prep.run.dt, late)


def _metrics_row(sums, params, dt, late):
    """One run's `METRICS` from its `loop_sums` and the late amplitude estimates."""
    loop, sample = sums_metrics(sums, params, dt)
    return jnp.stack([*loop, jnp.std(late), *sample])


def surface_metrics(
    prep: Prepared,
    control,
    *,
    params=None,
    spread: bool = False,
    truncate: float | None = None,
    per_replica: bool = False,
    by_surface: bool = False,
    devices: bool = False,
):
    """(surfaces, len(METRICS)) metrics of ``control`` on every surface of ``prep`` (the mean over
    its replicas, `tuning.problem.replicate`); the last, the standard deviation of the loop's
    amplitude estimate over the last fifth of the run, separates a settled loop from one that
    still oscillates. ``params``: the instrument (default ``prep.params``; see `configure`).
    ``spread``: also return the replicas' standard error of each mean. ``per_replica``: return
    (surfaces, replicas, METRICS) instead, every run's own metrics. ``truncate``: run in segments
    of that many periods with the gradient stopped between them (the late spread is then read
    once per segment). ``by_surface``: vmap each surface's replicas on their own, the surface a
    constant of its runs, instead of all runs at once with the surface batched like the state
    (the same numbers; a sweep's vmap over points then reads one surface for all its points
    instead of gathering each run's, several times faster per trajectory-step). ``devices``:
    split the runs over the host's devices (`afmjax.devices.spread_vmap`: each core runs its
    share; the numbers are one device's up to float32 rounding). The runs are padded to whole
    vector lanes (`afmjax.devices.lane_vmap`; the numbers unchanged)."""
    params = prep.params if params is None else params

    def one(surface, y0, key=None):
        return _run_row(prep, params, control, surface, y0, key)

    args = _run_args(prep)
    if truncate is not None and truncate < prep.problem.periods and prep.problem.lines > 1:
        raise aj.ParameterError("truncate", truncate, "None over several lines (or the smoothing gradient)")
    if truncate is not None and truncate < prep.problem.periods:

        def segmented(s, y0, *key):
            return _truncated_run(prep, params, control, s, y0, truncate, *key)

        runs = aj.devices.lane_vmap(segmented)(*args)
    elif by_surface and (prep.problem.family is None or prep.replicas == 1):  # a family's runs differ
        r = prep.replicas
        runs = jnp.concatenate(
            [
                aj.devices.lane_vmap(lambda *a, s=s: one(jax.tree.map(lambda x: x[s * r], prep.surfaces), *a))(
                    *(a[s * r : (s + 1) * r] for a in args[1:])
                )
                for s in range(prep.initial.shape[0] // r)
            ]
        )
    else:
        runs = (aj.devices.spread_vmap(one, lane_pad=True) if devices else aj.devices.lane_vmap(one))(*args)
    runs = runs.reshape(-1, prep.replicas, runs.shape[-1])
    if per_replica:
        return runs
    mean = jnp.mean(runs, axis=1)
    if not spread:
        return mean
    return mean, jnp.std(runs, axis=1) / jnp.sqrt(max(prep.replicas - 1, 1))


def _run_row(prep: Prepared, params, control, surface, y0, key=None):
    """One run's row of `METRICS`."""
    if prep.problem.lines > 1:
        return _lines_row(prep, params, control, surface, y0, key)
    result = aj.simulate(params, surface, prep.run, initial=y0, control=control, key=key)
    estimate = result.trace.estimate
    late = estimate[-max(2, estimate.shape[0] // 5) :]
    return _metrics_row(loop_sums(result, params), params, prep.run.dt, late)


def _run_args(prep: Prepared) -> tuple:
    """Every run's (surface, initial state[, noise key]), stacked."""
    return (prep.surfaces, prep.initial) + (() if prep.keys is None else (jnp.asarray(prep.keys),))


def points_metrics(prep: Prepared, names, values):
    """(points, surfaces, len(METRICS)): `surface_metrics` (``by_surface=True``) of
    ``with_gains(prep.control, names, v)`` for every row v of ``values`` (points, len(names)),
    the same numbers.

    Why: vmapping `surface_metrics` over points puts each surface's replicas innermost, so that a
    step's arrays are (points, replicas) and every operand that is the points' (their gains) or
    the replicas' (their states, keys) is broadcast along the other axis; XLA's CPU loops then
    vectorise badly (measured: a sweep of 2 replicas a surface ~4x, of 8 ~2.5x the cost a
    trajectory-step of 1). Here the points are the inner vmap, a step's arrays (replicas, points):
    each surface read once, and a run's vectors run along the points."""
    params = prep.params
    r = prep.replicas
    args = _run_args(prep)
    same = prep.problem.family is None or r == 1  # a family's runs differ: each run its own surface
    rows = []
    for s in range(prep.initial.shape[0] // r):
        shared = jax.tree.map(lambda x, s=s: x[s * r], prep.surfaces)

        def replica(surface, *a, shared=shared):
            surface = shared if same else surface
            return jax.vmap(lambda v: _run_row(prep, params, with_gains(prep.control, names, v), surface, *a))(values)

        rows.append(jax.vmap(replica)(*(jax.tree.map(lambda x, s=s: x[s * r : (s + 1) * r], a) for a in args)))
    runs = jnp.moveaxis(jnp.concatenate(rows), 1, 0)  # (points, runs, METRICS)
    return jnp.mean(runs.reshape(runs.shape[0], -1, r, runs.shape[-1]), axis=2)


BUDGET_PENALTY = 30.0  # a surface 10 % over the sample budget counts 4x its error


class Budget(NamedTuple):
    """The sample budget: the most energy [aJ] the sample may take per drive period
    (``dissipation_aj``), the largest contact force [nN] (``force_nn``, meaningful only
    where contact is resolved: impact 'none') and the largest fraction of the run the tip may
    spend off the sample (``probe_loss``, its excess relative to the bound or to `LOSS_FLOOR`,
    the larger), on any surface; None: that one unbounded."""

    dissipation_aj: float | None = None
    force_nn: float | None = None
    probe_loss: float | None = None


# a probe-loss bound's excess is relative to the bound or to 1 % of the run, the larger: a bound
# of 0 (the manual loop never lost the tip) still has a slope to come back along
LOSS_FLOOR = 0.01


def as_budget(budget) -> Budget:
    """``budget`` as a `Budget`: None (none), a number (the dissipation [aJ per period]) or a `Budget`."""
    if budget is None:
        return Budget()
    return budget if isinstance(budget, Budget) else Budget(dissipation_aj=float(budget))


def _excesses(metrics, budget: Budget, xp):
    """Per surface, the relative excess over each bound of ``budget`` (0 within it)."""
    out = []
    for bound, key in ((budget.dissipation_aj, "dissipation_aJ_per_period"), (budget.force_nn, "peak_force_nN")):
        if bound is not None:
            out.append(xp.maximum(metrics[:, METRICS.index(key)] / bound - 1.0, 0.0))
    if budget.probe_loss is not None:
        loss = metrics[:, METRICS.index("probe_loss_fraction")]
        out.append(xp.maximum((loss - budget.probe_loss) / max(budget.probe_loss, LOSS_FLOOR), 0.0))
    return out


def over_budget(metrics, budget) -> np.ndarray:
    """True for the surfaces of (surfaces, METRICS) ``metrics`` over any bound of ``budget``."""
    ex = _excesses(np.asarray(metrics), as_budget(budget), np)
    return np.any(np.stack(ex) > 0, axis=0) if ex else np.zeros(np.shape(metrics)[0], bool)


def _terms(metrics, weights, objective: str, scale=None):
    """Per surface the objective's term of (surfaces, ..., METRICS) ``metrics`` before the budget:
    ISE (or the squared topography RMSE) + the weighted RMSE, peak force and probe loss.
    ``scale``: the RMSE each run's own is multiplied by for the squared one (per surface, the
    mean's), so that the runs' terms average to the mean's."""
    rmse = metrics[..., 1]
    if objective == "topography":
        error = rmse**2 if scale is None else rmse * scale
    else:
        error = metrics[..., 0]
    return error + weights[0] * rmse + weights[1] * metrics[..., 3] + weights[2] * metrics[..., 2]


def _charged(per, metrics, budget, axis=()):
    """``per`` (per surface, with ``axis`` appended to the factors) times the budget's factors of
    (surfaces, METRICS) ``metrics``: 1 + `BUDGET_PENALTY` x the relative excess, one per bound."""
    for excess in _excesses(metrics, as_budget(budget), jnp):
        per = per * jnp.expand_dims(1.0 + BUDGET_PENALTY * excess, axis)
    return per


def combine(metrics, *, robust: str = "mean", weights=(0.0, 0.0, 0.0), budget=None, objective: str = "ise"):
    """One objective from (surfaces, METRICS) ``metrics``: ISE + w_rmse RMSE + w_force F_peak +
    w_loss loss per surface (``objective`` 'topography': the squared topography RMSE [nm^2] in
    place of the ISE, `tuning.Problem`), then the ``robust`` 'mean' or 'worst' over surfaces. ``budget``: the
    sample budget (`Budget`, or a number: the most energy [aJ] the sample may take per drive
    period on any surface; None: none); a surface over a bound has its term multiplied by 1 +
    `BUDGET_PENALTY` x the relative excess (a factor per bound), so that tuners keep to it
    (a penalty, not a wall: the smoothed and sampled tuners need a slope to come back)."""
    per = _charged(_terms(metrics, weights, objective), metrics, budget)
    if robust == "mean":
        return jnp.mean(per)
    if robust == "worst":
        return jnp.max(per)
    raise aj.ParameterError("robust", robust, "mean or worst")


def combine_runs(runs, *, robust: str = "mean", weights=(0.0, 0.0, 0.0), budget=None, objective: str = "ise"):
    """Per run, the share of `combine`'s objective from (surfaces, replicas, METRICS) ``runs``:
    (replicas,) scores whose mean is `combine` of the replicas' mean metrics. Run r's score is
    its own term on every surface (run r of each: common random numbers) times the budget's
    factor of the mean, then the mean over surfaces (``robust`` 'worst': the surface worst on
    the mean). Two loops' scores on the same runs pair run by run."""
    mean = jnp.mean(runs, axis=1)
    scale = mean[:, 1][:, None] if objective == "topography" else None
    per = _charged(_terms(runs, weights, objective, scale), mean, budget, axis=(1,))
    if robust == "mean":
        return jnp.mean(per, axis=0)
    if robust == "worst":
        return per[jnp.argmax(_charged(_terms(mean, weights, objective), mean, budget))]
    raise aj.ParameterError("robust", robust, "mean or worst")


def objective(prep: Prepared, names, values, *, robust: str = "mean", weights=(0.0, 0.0, 0.0), truncate=None):
    """The robust objective of the gains ``names`` = ``values`` (SI) on ``prep`` (``truncate``: see
    `surface_metrics`): `combine` of its metrics, and with an envelope (``prep.envelope``, see
    `tuning.problem.envelope_problem`) the mean of that and the same on the envelope's corner,
    each under its own sample budget (`budget_at`), so that a pick must hold at both."""

    def score(metrics, budget, kind):
        return combine(metrics, robust=robust, weights=weights, budget=budget, objective=kind)

    return _scored(prep, names, values, score, truncate=truncate)


def run_scores(prep: Prepared, names, values, *, robust: str = "mean", weights=(0.0, 0.0, 0.0)):
    """Per replica, the share of `objective`'s value (`combine_runs`; with an envelope the mean
    of the problem's and the corner's, replica r of each): (replicas,) scores whose mean is the
    objective, for comparing two loops run by run on the same runs."""

    def score(runs, budget, kind):
        return combine_runs(runs, robust=robust, weights=weights, budget=budget, objective=kind)

    return _scored(prep, names, values, score, per_replica=True)


def _scored(prep: Prepared, names, values, score, **metrics):
    """``score(metrics, budget, objective)`` of the gains on ``prep`` (`surface_metrics` with the
    ``metrics`` options), over the envelope, each part under its own budget."""

    def one(p):
        tuned, control = configured(p, tuple(names), values)
        return score(surface_metrics(tuned, control, **metrics), budget_at(p, prep), p.problem.objective)

    return over_envelope(prep, one)


def budget_at(p: Prepared, prep: Prepared):
    """The sample budget on ``p``, ``prep`` or its envelope's corner: the corner's own
    (``prep.envelope.budget``, ZN-PI's dissipation there, set by `tuning.compare`) where it has
    one, else ``prep``'s. A corner faster over taller features takes more energy under any loop
    (ZN-PI's own loop took 11 % over the problem's budget there on the soft lever), so one budget
    for both would charge every loop stiff enough to track at the corner."""
    return p.budget if p.budget is not None else prep.budget


def over_envelope(prep: Prepared, score):
    """``score(prep)``, or with an envelope (``prep.envelope``) the mean of it and
    ``score(prep.envelope)``, each divided by its part's ``scale`` (`tuning.compare` sets ZN-PI's
    objective there, so that the mean is of ratios to the manual loop): the one rule by which
    every tuner selects over the envelope. Faster over taller features, the corner's error is
    the larger under any loop, and the plain mean of the two selected for the corner: three
    seeds of the screened default tune then judged 0.50-0.58x ZN-PI on the problem
    (`experiments/tune_seeds.py`, docs/tuning.md)."""
    value = score(prep)
    if prep.envelope is None:
        return value
    return 0.5 * (value / prep.scale + score(prep.envelope) / prep.envelope.scale)
