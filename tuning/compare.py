"""Every tuning method on one problem, each judged on the same replicated exact-mode runs.

`compare` is what ``afmjax tune`` prints and the tuning notebook shows: one entry per method
with its gains (SI), the robust exact objective and its standard error, per-surface metrics,
evaluations and wall time, plus the data the plots need (the grid, the tuner's history, the
error traces).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

import afmjax as aj

from .autotune import RACE_FRACTION
from .budget import check_force_bound, manual_bounds
from .finalist import FINALISTS
from .judge import Judged, evaluate
from .kept import Kept
from .methods import (
    FEEDFORWARD_METHODS,
    LOOP_PREFIX,
    METHODS,
    REGISTRY,
    Context,
    default_start,
    loop_method,
    search_defaults,
)
from .objective import METRICS, SAMPLE_METRICS, Budget, combine, over_budget
from .problem import (
    DETECTOR_NOISE,
    Prepared,
    Problem,
    envelope_problem,
    gain_ranges,
    held_out_problem,
    prepare,
    problem_dict,
    q_floor_of,
    replicate,
    surface_labels,
)
from .stats import paired_ratio

__all__ = [
    "METHODS",
    "DEFAULT_METHODS",
    "LINE_METHODS",
    "Comparison",
    "Judged",
    "compare",
    "evaluate",
    "better_zn",
    "check_force_bound",
]

# CMA-ES at 4x grad-q's budget took 256 s here, longer than the rest of the default tune (149 s): asked for by name
DEFAULT_METHODS = ("zn", "zn-thesis", "simc", "grid", "grad", "grad-q")
# a problem over several lines: feedback alone (ZN, the grid) against ZN with the untuned feedforward
# and the gradient tuner shaping feedback and feedforward together. The feedback-only gradient tuner
# ('grad', by name) took 537 of the 1291 s the default took with it and came out level with the grid
LINE_METHODS = ("zn", "zn-ff", "grid", "grad-ff")


class Comparison(NamedTuple):
    """``results``: one dict per method (see `compare`); ``extra``: the grid ({names, values,
    objective, metrics}), the gradient tuner's ``history``, ``traces`` {method: (surfaces, records)
    estimated amplitude [nm] of the first replica}, ZN's ``ultimate``; ``judge``: the replicated
    exact-mode problem every method was judged on."""

    results: list
    extra: dict
    judge: Prepared


def compare(
    problem: Problem,
    *,
    methods: Sequence[str] | None = None,
    replicas: int = 32,
    select_replicas: int = 8,
    robust: str = "mean",
    grid: int = 12,
    kp_range: tuple[float, float] | None = None,
    ki_range: tuple[float, float] | None = None,
    grid_out: str | None = None,
    start: dict | None = None,
    steps: int | None = None,
    learning_rate: float | None = None,
    starts: int = 2,
    race_fraction: float = RACE_FRACTION,
    truncate: float | None = 20.0,
    traces: bool = False,
    progress: bool = True,
    on_result: Callable[[dict], None] | None = None,
    out: str | None = None,
    replica_noise: str = "instrument",
    temperature: float = 300.0,
    detector_noise: float = DETECTOR_NOISE,
    gradient: str = "smoothing",
    max_dissipation_aj: float | None = None,
    max_force_nn: float | None = None,
    references: bool = True,
    held_out: bool = True,
    seed: int = 0,
    time_budget_s: float | None = None,
    finalists: int = FINALISTS,
    screen: int | None = None,
    stall: int | None = None,
    directions: int | None = None,
    race_directions: int | None = None,
) -> Comparison:
    """Tune ``problem`` with each of ``methods`` and judge every result on the same exact runs.

    The grid, the gradient tuners and CMA-ES select their gains on runs disjoint from the
    judging ones; every result carries its mean, standard error and paired ratio to ZN-PI.

    Args:
        problem: the tuning problem (`tuning.make_problem`).
        methods: names from `METHODS` (None: `DEFAULT_METHODS`, or `LINE_METHODS` for a
            problem over several lines).
        replicas: judging runs per surface.
        select_replicas: selecting runs per surface of the gradient tuners and CMA-ES (the grid
            selects on one per surface).
        robust: 'mean' or 'worst' over the surfaces.
        grid: points per axis of the grid's log grid.
        kp_range: the grid's Kp range (MIN, MAX) [-] (None: `tuning.problem.gain_ranges`).
        ki_range: the grid's Ki range (MIN, MAX) [1/s] (None: `tuning.problem.gain_ranges`,
            scaled to the lever's amplitude time constant).
        grid_out: a folder to keep and resume the grid's chunks.
        start: the gradient tuner's start, {setting: SI value} (default Kp 1, Ki 1e4 /s scaled
            like the grid's Ki range to the lever, and the lock-in bandwidth,
            `tuning.methods.default_start`; grad-q adds q_effective).
        steps: gradient iterations at most (the winning path's, race included; each chain's with
            race_fraction 1); None: `search_defaults`'.
        learning_rate: Adam's step in log units; None: `search_defaults`'.
        starts: gradient chains (`tuning.autotune.raced`), each from the start with its own
            random directions.
        race_fraction: the fraction of ``steps`` the chains race before the best goes on alone
            (default a third); 1: every chain runs all its steps. The final pick chooses among
            every chain's best points either way (``finalists``).
        truncate: AD gradients backpropagate through segments of this many periods.
        traces: keep each method's error traces (for the plots).
        progress: progress bars on stderr.
        on_result: called with each method's entry as soon as it is done (the CLI prints it).
        out: a folder where each finished method is kept (``methods/NAME.pkl``, written
            atomically); a rerun with the same settings loads those instead of recomputing.
        replica_noise: what makes replicas differ: 'instrument' (the thermal force and the
            detector's noise), 'thermal' or 'offset' (`tuning.replicate`).
        temperature: of noisy replicas [K].
        detector_noise: the detector's white noise of 'instrument' replicas [m/sqrt(Hz)].
        gradient: the gradient tuners' estimator: 'smoothing', 'reverse' or 'forward'.
        seed: the gradient tuners' and CMA-ES's random seed (smoothing directions, raced chains,
            CMA-ES's sampling): another seed, another search path.
        max_dissipation_aj: the sample budget, the most energy [aJ] the sample may take per
            drive period on any surface; tuners keep to it (`tuning.objective.combine`) and a
            pick over it is marked (``within_budget``, ``over_budget``). None: what ZN-PI's
            loop gives on the instrument without Q-control (its largest surface).
        max_force_nn: the most contact force [nN] on any surface, kept to and marked alike;
            only where contact is resolved (the problem's impact 'none': with the impact law
            the contact is an impulse, which the peak force leaves out). None: unbounded.
        references: re-tune ZN-PI and the PI grid at every Q-controlled pick's Q_eff, and
            judge the pick against the better ZN-PI (see `_references`).
        held_out: judge every pick on conditions no method selected on
            (`tuning.problem.held_out_problem`, fresh noise streams): ``held_out`` in each entry.
        time_budget_s: the seconds the whole comparison may take [s]: the gradient tuners end
            their iterations by when what is left to do must start (each later pick's judging
            and every pick's held-out judging, at the time the first judging took: `_reserve`),
            keeping their best so far; None: no limit.
        finalists: the grid and the gradient tuners re-select among their this many best points
            on fresh runs, `FINAL_REPLICAS` per surface that neither selection nor judging uses
            (`tuning.finalist`); 0: each keeps its search's own best.
        screen: grad-ff first screens this many points of its search box on one run per surface
            and starts its chains from the best (`tuning.screen`); 0: every chain at ZN-PI's point;
            None: `search_defaults`'.
        stall: a smoothing chain ends after this many iterations without a new best (0: never;
            None: `search_defaults`').
        directions: the smoothing gradient's antithetic pairs per iteration (2 K + 1 exact
            evaluations); None: `search_defaults`'.
        race_directions: the pairs of the raced chains' iterations (`tuning.autotune.raced`);
            None: ``directions``.

    Returns:
        A `Comparison`: ``results`` (one dict per method), the judge's prepared problem and
            the per-replica runs in ``extra``.
    """
    if methods is None:
        methods = LINE_METHODS if problem.lines > 1 else DEFAULT_METHODS
    runners = {}  # label -> method function: the registry's, or a given loop file's (`loop_method`)
    for m in methods:
        if m.startswith(LOOP_PREFIX):
            label, fn = loop_method(m[len(LOOP_PREFIX) :], problem)
        elif m in METHODS:
            label, fn = m, REGISTRY[m]
        else:
            raise aj.ParameterError("methods", m, f"from {', '.join(METHODS)}, or loop:FILE.toml (a loop file)")
        if m in FEEDFORWARD_METHODS and problem.lines < 2:
            raise aj.ParameterError("methods", m, "a problem over >= 2 lines (--lines N), for feedforward")
        if label in runners:
            raise aj.ParameterError("methods", m, f"methods named once each ({label} twice)")
        runners[label] = fn
    methods = list(runners)
    if robust not in ("mean", "worst"):
        raise aj.ParameterError("robust", robust, "mean or worst")
    start = default_start(problem) if start is None else dict(start)
    given = dict(steps=steps, learning_rate=learning_rate, screen=screen, stall=stall, directions=directions)
    steps, learning_rate, screen, stall, directions = (
        v if v is not None else search_defaults(problem)[k] for k, v in given.items()
    )
    if not (isinstance(screen, int) and (screen == 0 or screen >= 2)):
        raise aj.ParameterError("screen", screen, "0 (no screen) or a whole number >= 2 of points screened")
    auto_kp, auto_ki = gain_ranges(problem)
    kp_range = auto_kp if kp_range is None else kp_range
    ki_range = auto_ki if ki_range is None else ki_range
    if max_dissipation_aj is not None and not (np.isfinite(max_dissipation_aj) and max_dissipation_aj > 0):
        raise aj.ParameterError(
            "max_dissipation_aj", max_dissipation_aj, "an energy > 0 aJ per period (or None: ZN-PI's)"
        )
    check_force_bound(problem, max_force_nn)
    if not (isinstance(finalists, int) and not isinstance(finalists, bool) and finalists >= 0):
        raise aj.ParameterError("finalists", finalists, "a whole number >= 0 of points re-selected (0: off)")
    if time_budget_s is not None and not (np.isfinite(time_budget_s) and time_budget_s > 0):
        raise aj.ParameterError("time_budget_s", time_budget_s, "a time > 0 s (or None: no limit)")
    t_start = time.perf_counter()
    exact = prepare(problem)
    noise = dict(noise=replica_noise, temperature=temperature, detector_noise=detector_noise)
    judges = {problem.q_effective: replicate(exact, replicas, **noise)}
    judge = judges[problem.q_effective]
    results, extra = [], {}
    options = dict(
        grid=grid,
        kp_range=kp_range,
        ki_range=ki_range,
        grid_out=grid_out,
        start=start,
        steps=steps,
        learning_rate=learning_rate,
        starts=starts,
        race_fraction=race_fraction,
        truncate=truncate,
        gradient=gradient,
        seed=seed,
        finalists=finalists,
        screen=screen,
        stall=stall,
        directions=directions,
        race_directions=race_directions,
    )
    settings = {k: v for k, v in options.items() if k != "grid_out"} | {
        "problem": problem_dict(problem),
        "replicas": replicas,
        "select_replicas": select_replicas,
        "robust": robust,
        "traces": traces,
        "replica_noise": replica_noise,
        "temperature": temperature if replica_noise != "offset" else None,
        "detector_noise": detector_noise if replica_noise == "instrument" else None,
        "max_dissipation_aj": max_dissipation_aj,
        "max_force_nn": max_force_nn,
        "references": references,
        "held_out": held_out,
    }
    keep = Kept(out, settings) if out is not None else None
    labels = surface_labels(problem)
    judging = []  # seconds each judged evaluation took, for the time budget's reserve

    def context(q, budget, corner=None, scales=(1.0, 1.0)):
        """The methods' context on the instrument at Q_eff ``q`` (the problem's own: its prepared
        runs) under the sample ``budget``, and ``corner``'s at the envelope's corner (None:
        ``budget``); ``scales``: the problem's and the corner's divisors (`over_envelope`)."""
        mine = q == problem.q_effective
        own = exact if mine else prepare(dataclasses.replace(problem, q_effective=q))
        own = own._replace(budget=budget, scale=scales[0])
        if own.envelope is not None:
            own = own._replace(envelope=own.envelope._replace(budget=corner, scale=scales[1]))
        # another instrument shares nothing: not ZN's ultimate-gain search, not the grid's folder
        shared, opts = (extra, options) if mine else ({}, dict(options, grid_out=None))
        # methods that pick gains by the exact objective (grid, gradient) pick on runs disjoint from
        # the judging ones: otherwise the luck of the judging runs would be selected for
        sel = replicate(own, select_replicas, offset=replicas, **noise)
        return Context(
            dataclasses.replace(problem, q_effective=q), own, sel, noise, replicas, robust, opts, progress, shared
        )

    def judged_at(q, gains):
        if q not in judges:
            # judged on the problem alone: the envelope is what tuners select on
            judges[q] = replicate(
                prepare(dataclasses.replace(problem, q_effective=q, envelope=None)), replicas, **noise
            )
        t = time.perf_counter()
        out = evaluate(judges[q], gains, traces=traces)
        judging.append(time.perf_counter() - t)
        return out

    # the sample budget: given, or what ZN-PI's loop gives the sample on the instrument without
    # Q-control (its largest surface), so that no tuned loop treats the sample harder than the
    # manual method does; tuned on the topography, which a loop can lower by leaving the tip off
    # the falling side of tall features, the tip may be off no longer than under ZN-PI either.
    # The envelope's corner gets ZN-PI's own there: faster over taller features, the manual loop
    # itself takes more than on the problem, and the problem's budget would penalise it
    dissipation, manual, loss, at_zn = max_dissipation_aj, None, None, None
    corner = Budget(max_dissipation_aj, max_force_nn, None)
    if dissipation is None or problem.objective == "topography" or problem.envelope is not None:
        t1 = time.perf_counter()
        plain = context(None, None)
        r = REGISTRY["zn"](plain)
        gains = {k: float(v) for k, v in r.gains.items()}
        runs = judged_at(None, gains)
        dissipation, loss = manual_bounds(runs, dissipation, problem.objective, select_replicas)
        if problem.envelope is not None:  # the corner's judging streams (offset 0), no method's
            at = replicate(prepare(envelope_problem(dataclasses.replace(problem, q_effective=None))), replicas, **noise)
            at_zn = evaluate(at, gains)
            at_dissipation, at_loss = manual_bounds(at_zn, max_dissipation_aj, problem.objective, select_replicas)
            corner = Budget(at_dissipation, max_force_nn, at_loss)
        manual = (r, runs, time.perf_counter() - t1)
    budget = Budget(dissipation, max_force_nn, loss)
    extra["budget_aJ_per_period"] = dissipation
    extra["budget_force_nN"] = max_force_nn
    extra["budget_probe_loss"] = loss
    if problem.envelope is not None:
        extra["budget_corner_aJ_per_period"] = corner.dissipation_aj
        extra["budget_corner_probe_loss"] = corner.probe_loss
    scales = (1.0, 1.0)
    if at_zn is not None:  # the envelope's two parts as ratios to ZN-PI's objective on each
        kind = dict(robust=robust, objective=problem.objective)
        scales = tuple(float(combine(j.metrics, budget=b, **kind)) for j, b in ((runs, budget), (at_zn, corner)))
        extra["objective_scales"] = list(scales)
    ctx = context(problem.q_effective, budget, corner, scales)
    bar = aj.progress.bar(len(methods), desc="tune", unit="method", quiet=not progress)
    for method in methods:
        bar.set_postfix_str(method)
        if keep is not None and (kept := keep.load(method)) is not None:
            entry, parts = kept
            _add(results, extra, method, entry, parts, on_result)
            bar.update(1)
            continue
        t1 = time.perf_counter()
        if method == "zn" and manual is not None and problem.q_effective is None:
            r, judged, wall = manual  # the budget's run: ZN-PI judged on these same replicas
            t1 -= wall
        else:
            if time_budget_s is not None:
                later = len(methods) - methods.index(method)  # this pick and the ones after it
                options["deadline"] = t_start + time_budget_s - _reserve(judging, later, len(methods), held_out)
            r = runners[method](ctx)
            judged = None
        parts = dict(r.parts)
        gains = {k: float(v) for k, v in r.gains.items()}
        # a tuned Q-control is judged on its own instrument, engaged at its Q_eff (same replicas)
        q = gains.pop("q_effective", problem.q_effective)
        if q is not None:  # what the instrument gave: a request below the drive limit's floor gets the floor
            q = max(q, q_floor_of(problem))
        if judged is None:
            judged = judged_at(q, gains)
        if q is not None:
            gains["q_effective"] = q
        entry = _entry(method, r, gains, judged, labels, robust, budget, problem.objective)
        entry["wall_s"] = time.perf_counter() - t1
        parts["runs"] = judged.runs[:, :, 0]  # every judged run's ISE, for the paired comparison
        parts["topography_runs"] = judged.runs[:, :, METRICS.index("topography_rmse_nm")]
        if judged.traces is not None:
            parts["trace"] = judged.traces
        extra.setdefault("topography_runs", {})[method] = parts["topography_runs"]
        _ratio_to_zn(entry, parts["runs"], extra, robust, labels)
        if keep is not None:
            keep.save(method, entry, parts)
        _add(results, extra, method, entry, parts, on_result)
        bar.update(1)
    bar.close()
    for entry in results:  # ZN came after some methods: their ratios now
        if "ratio_to_zn" not in entry:
            _ratio_to_zn(entry, extra.get("runs", {}).get(entry["method"]), extra, robust, labels)
    if references:
        # the references at another Q_eff select under the same budgets, the corner's included
        at_q = lambda q, b: context(q, b, corner, scales)  # noqa: E731
        args = (results, extra, at_q, judged_at, robust, labels, budget, problem.q_effective, progress)
        _references(*args, problem.objective)
    if held_out:
        _held_out(results, problem, replicas, noise, robust, budget, progress)
    return Comparison(results, extra, judge)


def _reserve(judging, later: int, n_methods: int, held_out: bool) -> float:
    """Seconds to keep for what follows a method's search: the judging of ``later`` picks and,
    with ``held_out``, every pick's held-out judging (half the periods at twice the speed: half a
    judging each, and once the compiling of its own program), from the judgings seen so far (the
    shortest is one without compiling, the longest less it the compiling; 0 before any)."""
    if not judging:
        return 0.0
    each, compiling = min(judging), max(judging) - min(judging)
    return each * later + ((0.5 * each * n_methods + compiling) if held_out else 0.0)


def _held_out(results, problem, replicas, noise, robust, budget, progress):
    """Every pick judged on `tuning.problem.held_out_problem` with fresh noise streams (seed 1;
    offset replicas past the selecting ones), paired to ZN-PI there (and, for a Q-controlled
    pick with its references, to the better of ZN-PI plain and re-tuned at its Q_eff)."""
    held = held_out_problem(problem)
    fresh = dict(noise, seed=1)
    judges = {}
    labels = surface_labels(held)
    bar = aj.progress.bar(len(results), desc="held out", unit="method", quiet=not progress)

    def runs_of(gains):
        gains = dict(gains)
        q = gains.pop("q_effective", problem.q_effective)
        if q not in judges:
            judges[q] = replicate(prepare(dataclasses.replace(held, q_effective=q)), replicas, **fresh)
        return evaluate(judges[q], gains)

    zn = next((e for e in results if e["method"] == "zn"), None)
    zn_runs = runs_of(zn["gains"]).runs if zn is not None else None
    for e in results:
        judged = zn_runs if e is zn else runs_of(e["gains"]).runs
        ise = judged[:, :, 0]
        mean = judged.mean(axis=1)
        col = METRICS.index("dissipation_aJ_per_period")
        out = {
            "surfaces": list(labels),
            "scan_speed_m_s": held.scan_speed,
            "periods": held.periods,
            "seed": 1,
            "objective": float(combine(mean, robust=robust, objective=problem.objective)),
            "surfaces_ise_nm2_s": mean[:, 0].tolist(),
            "surfaces_dissipation_aJ_per_period": mean[:, col].tolist(),
            "surfaces_topography_rmse_nm": mean[:, METRICS.index("topography_rmse_nm")].tolist(),
            # the fraction of the run the tip spends lifted off: there the amplitude error is
            # capped at A_f - A_r whatever the loop does, and ISE tells loops apart less
            "surfaces_probe_loss_fraction": mean[:, METRICS.index("probe_loss_fraction")].tolist(),
            "within_budget": not bool(np.any(over_budget(mean, budget))),
        }
        if zn_runs is not None:
            same = e.get("references", {}).get("zn")
            if same is not None and "gains" in same:  # ZN re-tuned at the pick's Q_eff, where it could be
                r = better_zn(ise, zn_runs[:, :, 0], runs_of(same["gains"]).runs[:, :, 0], robust=robust)
                r.pop("best")
                out |= r
            else:
                pr = paired_ratio(ise, zn_runs[:, :, 0], robust=robust)
                out |= {"ratio_to_zn": pr["robust"], "ratio_to_zn_ci95": list(pr["robust_ci"])}
            topo = METRICS.index("topography_rmse_nm")  # what the image shows, paired to ZN-PI's
            t = paired_ratio(judged[:, :, topo], zn_runs[:, :, topo], robust="mean")
            out |= {"topography_ratio_to_zn": t["robust"], "topography_ratio_to_zn_ci95": list(t["robust_ci"])}
        e["held_out"] = out
        bar.update(1)
    bar.close()


def _entry(method, r, gains, judged: Judged, labels, robust, budget, kind: str = "ise") -> dict:
    """One method's result: its gains, the robust objective (``kind``, `tuning.Problem`'s
    ``objective``) with its standard error, and per surface the tracking metrics and what the
    sample feels (replica mean and 95th percentile)."""
    metrics, se = judged.metrics, judged.se
    # each surface's term and its standard error (of RMSE^2: 2 RMSE se_RMSE, to first order); the
    # robust objective's: of the mean over surfaces, or of the worst one
    term, term_se = metrics[:, 0], se[:, 0]
    if kind == "topography":
        term, term_se = metrics[:, 1] ** 2, 2 * metrics[:, 1] * se[:, 1]
    worst = int(np.argmax(term))
    objective_se = term_se[worst] if robust == "worst" else float(np.sqrt(np.sum(term_se**2))) / len(se)
    p95 = np.percentile(judged.runs, 95, axis=1)
    col = METRICS.index
    surfaces = {}
    for s, name in enumerate(labels):
        m, e = metrics[s], se[s]
        row = {
            "ise_nm2_s": float(m[0]),
            "ise_se_nm2_s": float(e[0]),
            "topography_rmse_nm": float(m[1]),
            "probe_loss_fraction": float(m[2]),
            "peak_force_nN": float(m[3]),
        }
        for key in SAMPLE_METRICS:
            row[key] = float(m[col(key)])
            row[key + "_p95"] = float(p95[s, col(key)])
        surfaces[name] = row
    over = [name for name, o in zip(labels, over_budget(metrics, budget), strict=True) if o]
    return {
        "method": method,
        "gains": gains,
        "objective": float(combine(metrics, robust=robust, objective=kind)),
        "objective_se": float(objective_se),
        "surfaces": surfaces,
        "within_budget": not over,
        "over_budget": over,
        "evaluations": int(r.evaluations),
        "trajectory_steps": int(r.trajectory_steps),
    } | r.info


def _ratio_to_zn(entry, runs, extra, robust, surfaces):
    """``entry``'s paired ratio to ZN-PI (robust and per surface, with bootstrap 95 % intervals),
    once ZN's judged runs are known."""
    zn_runs = extra.get("runs", {}).get("zn")
    if entry["method"] == "zn":
        zn_runs = runs
    if zn_runs is None or runs is None or np.shape(runs) != np.shape(zn_runs) or np.shape(runs)[1] < 2:
        return
    r = paired_ratio(runs, zn_runs, robust=robust)
    entry["ratio_to_zn"] = r["robust"]
    entry["ratio_to_zn_ci95"] = list(r["robust_ci"])
    for name, ratio, ci in zip(surfaces, r["surfaces"], r["surfaces_ci"], strict=True):
        entry["surfaces"][name]["ratio_to_zn"] = ratio
        entry["surfaces"][name]["ratio_to_zn_ci95"] = list(ci)
    # what the image shows: the topography RMSE, its mean over the surfaces paired against ZN-PI's
    topo = extra.get("topography_runs", {})
    mine, theirs = topo.get(entry["method"]), topo.get("zn")
    if mine is not None and theirs is not None and np.shape(mine) == np.shape(theirs):
        t = paired_ratio(mine, theirs, robust="mean")
        entry["topography_ratio_to_zn"] = t["robust"]
        entry["topography_ratio_to_zn_ci95"] = list(t["robust_ci"])


def _references(results, extra, context, judged_at, robust, labels, budget, own_q, progress, kind="ise"):
    """For every pick that runs Q-control at a Q_eff other than the problem's: ZN-PI re-tuned on
    that instrument and the PI grid re-run there, each judged on the pick's replicas. The pick's
    ``ratio_to_zn`` becomes the paired ratio to the better ZN-PI of the two (ZN fails at low Q,
    so the same-instrument ratio alone would flatter the tuner), both kept beside it
    (``ratio_to_zn_plain``, ``ratio_to_zn_same_q``), and ``ratio_to_grid_same_q`` says what
    the tuner adds over a grid on its own instrument."""
    zn_plain = extra.get("runs", {}).get("zn")
    cache = {}
    for entry in results:
        q = entry["gains"].get("q_effective")
        runs = extra.get("runs", {}).get(entry["method"])
        if q is None or q == own_q or runs is None or zn_plain is None:
            continue
        if q not in cache:
            ctx = context(q, budget)
            found = {}
            for name in ("zn", "grid"):
                try:
                    r = REGISTRY[name](ctx)
                except aj.ParameterError as e:  # ZN finds no ultimate gain at a low Q_eff: no such reference
                    if name != "zn":
                        raise
                    found[name] = {"failed": str(e)}
                    continue
                gains = {k: float(v) for k, v in r.gains.items()}
                judged = judged_at(q, gains)
                found[name] = {"gains": gains | {"q_effective": q}, "runs": judged.runs[:, :, 0]} | {
                    "entry": _entry(f"{name}@q", r, gains | {"q_effective": q}, judged, labels, robust, budget, kind)
                }
            cache[q] = found
        found = cache[q]
        ratios = better_zn(runs, zn_plain, found["zn"].get("runs"), robust=robust)
        grid = paired_ratio(runs, found["grid"]["runs"], robust=robust)
        best = ratios.pop("best")
        entry |= ratios
        entry["ratio_to_grid_same_q"], entry["ratio_to_grid_same_q_ci95"] = grid["robust"], list(grid["robust_ci"])
        entry["references"] = {name: f.get("entry", f) for name, f in found.items()}
        for s, name in enumerate(labels):
            entry["surfaces"][name]["ratio_to_zn"] = best["surfaces"][s]
            entry["surfaces"][name]["ratio_to_zn_ci95"] = list(best["surfaces_ci"][s])


def better_zn(runs, zn_plain, zn_same_q, *, robust: str = "mean") -> dict:
    """A pick's paired ratios (its judged ISEs ``runs``, (surfaces, replicas)) to ZN-PI on the
    instrument without Q-control and to ZN-PI re-tuned at the pick's Q_eff, and to the better
    of the two: the one with the lower robust error, so the larger ratio (``zn_same_q`` None:
    ZN found no ultimate gain there, the plain one alone). Returns
    {'ratio_to_zn', 'ratio_to_zn_ci95', 'zn_reference' ('plain' or 'same_q'),
    'ratio_to_zn_plain', ..._ci95, 'ratio_to_zn_same_q', ..._ci95, 'best': the better's
    `paired_ratio`}."""
    plain = paired_ratio(runs, zn_plain, robust=robust)
    same = None if zn_same_q is None else paired_ratio(runs, zn_same_q, robust=robust)  # None: ZN failed there
    better = "plain" if same is None or plain["robust"] >= same["robust"] else "same_q"
    best = plain if better == "plain" else same
    return {
        "ratio_to_zn": best["robust"],
        "ratio_to_zn_ci95": list(best["robust_ci"]),
        "zn_reference": better,
        "ratio_to_zn_plain": plain["robust"],
        "ratio_to_zn_plain_ci95": list(plain["robust_ci"]),
        "ratio_to_zn_same_q": None if same is None else same["robust"],
        "ratio_to_zn_same_q_ci95": None if same is None else list(same["robust_ci"]),
        "best": best,
    }


def _add(results, extra, method, entry, parts, on_result):
    results.append(entry)
    for key, value in parts.items():
        if key == "trace":
            extra.setdefault("traces", {})[method] = value
        elif key == "runs":
            extra.setdefault("runs", {})[method] = value
        elif key == "topography_runs":
            extra.setdefault("topography_runs", {})[method] = value
        else:
            extra[key] = value
    if on_result is not None:
        on_result(entry)
