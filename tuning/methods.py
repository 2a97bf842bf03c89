"""The tuning methods `compare` runs, as a registry of functions with one result type.

Each method is a function ``(Context) -> MethodResult`` registered under its name; `METHODS`
lists them in the order `compare` runs them by default. A method picks gains only: judging is
`compare`'s, the same for every method.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

import afmjax as aj
from afmjax.loop import FEEDFORWARD_DEFAULTS

from .autotune import RACE_FRACTION, SMOOTHING_DIRECTIONS, raced, raced_iterations
from .baselines import grid_best, simc, step_run_steps, zn, zn_thesis
from .cmaes import cma_tune
from .finalist import final_pick, fresh_runs
from .problem import KI_RANGE, Prepared, Problem, evaluation_steps, gain_ranges, prepare, replicate
from .screen import SCREEN_KEEP, SCREEN_POINTS, screen

__all__ = [
    "Context",
    "MethodResult",
    "REGISTRY",
    "METHODS",
    "register",
    "DEFAULT_START",
    "default_start",
    "search_defaults",
    "Q_START",
    "FF_START",
    "FEEDFORWARD_METHODS",
    "ADAPT_METHODS",
    "ADAPT_START",
    "LOOP_PREFIX",
    "loop_method",
]

DEFAULT_START = {"kp": 1.0, "ki": 1e4, "lockin_bandwidth": 20e3}


def default_start(problem) -> dict:
    """The gradient tuners' start on ``problem``'s lever: `DEFAULT_START`, its Ki scaled like the
    grid's range (`tuning.problem.gain_ranges`: by the tapping lever's amplitude time constant over
    this one's), so that a slow lever does not start at ten times its integral gain."""
    _, (ki_lo, _) = gain_ranges(problem)
    return DEFAULT_START | {"ki": DEFAULT_START["ki"] * ki_lo / KI_RANGE[0]}


# over lines a chain ends after this many iterations without a new best on its selecting runs
# (the same runs every iteration: no new best is no noise's verdict). Five seeds of the default
# tune: 0-16 % of grad-ff's work saved, four picks as without it, the fifth a better one
# (`experiments/stall_rule.py`, docs/tuning.md "What three minutes would take")
STALL = 3
# the smoothing gradient's pairs per iteration over lines: 2 (5 evaluations, not 9) judged worse
# held out on each of three seeds (0.57-0.68x ZN-PI against 0.44-0.52x)
DIRECTIONS = SMOOTHING_DIRECTIONS


def search_defaults(problem: Problem) -> dict:
    """The gradient search's defaults on ``problem``: over several lines grad-ff screens
    `tuning.screen.SCREEN_POINTS` points first and its chains refine from the best (12 steps
    of 0.3 in log units, a chain ending after `STALL` without a new best); on one line, where
    no method screens, 24 steps of 1.0 from the start, every one run."""
    if problem.lines > 1:
        return {"steps": 12, "learning_rate": 0.3, "screen": SCREEN_POINTS, "stall": STALL, "directions": DIRECTIONS}
    return {"steps": 24, "learning_rate": 1.0, "screen": 0, "stall": 0, "directions": SMOOTHING_DIRECTIONS}


# grad-ff's feedforward start (its gains start at ZN-PI's): the untuned defaults
# (`afmjax.loop.FEEDFORWARD_DEFAULTS`) with a lead of a fifth of the tapping lever's amplitude
# time constant 2Q/w = 112 us (tuned in log space, so not 0)
FF_START = {"ff_gain": 0.2, "ff_lead": 20e-6, "ff_bandwidth": 20e3}
Q_START = 50.0  # grad-q's starting Q_eff: half the tapping cantilever's Q


class Context(NamedTuple):
    """What every method may use: the ``problem``, its engaged ``exact`` runs (one per surface),
    the ``select`` runs (replicated, disjoint from the judging ones), the replicas' ``noise``
    settings (for `replicate`), ``replicas`` and ``robust``, the method ``options`` (grid, ranges,
    start, steps, learning_rate, truncate, gradient, grid_out), ``progress`` and ``shared``:
    what earlier methods left for later ones (ZN's ultimate-gain search, grad-q's budget)."""

    problem: Problem
    exact: Prepared
    select: Prepared
    noise: dict
    replicas: int
    robust: str
    options: dict
    progress: bool
    shared: dict


class MethodResult(NamedTuple):
    """``gains`` {name: SI value}; ``evaluations`` the objective or step-response evaluations it
    made; ``trajectory_steps`` the exact-model simulation work they cost (trajectories x steps);
    ``info``: JSON-able extras for the result (ZN's Ku, Tu); ``parts``: what plots and later
    methods need (the grid, the tuner's history, ZN's search)."""

    gains: dict
    evaluations: int
    trajectory_steps: int
    info: dict
    parts: dict


REGISTRY: dict[str, Callable[[Context], MethodResult]] = {}


def register(name: str):
    """Register the decorated ``(Context) -> MethodResult`` under ``name``."""

    def add(fn):
        REGISTRY[name] = fn
        return fn

    return add


def _evaluation_steps(ctx: Context, replicas: int, instrument: bool = False) -> int:
    """Trajectory-steps of one exact evaluation; ``instrument``: a tuned Q_eff, which re-engages
    once per evaluation (`tuning.objective.configured`)."""
    steps = evaluation_steps(ctx.exact, replicas)
    prep = ctx.exact
    while instrument and prep is not None:  # the problem, then its envelope's corner
        steps += int(round(prep.run.n_steps * prep.problem.warm_periods / prep.problem.periods))
        prep = prep.envelope
    return steps


def _baseline(ctx: Context, r: dict, keys=()) -> MethodResult:
    parts = {"ultimate": r["ultimate"]} if "ultimate" in r else {}
    info = {k: r[k] for k in keys}
    # one trajectory per step experiment
    return MethodResult(r["gains"], r["evaluations"], r["evaluations"] * step_run_steps(ctx.exact), info, parts)


@register("zn")
def _zn(ctx: Context) -> MethodResult:
    return _baseline(ctx, zn(ctx.exact, ctx.problem.form, ultimate=ctx.shared.get("ultimate")), ("ku", "tu_s"))


def _needs_lines(ctx: Context, method: str):
    if ctx.problem.lines < 2:
        raise aj.ParameterError("methods", method, "a problem over >= 2 lines (--lines N), for feedforward")


@register("zn-ff")
def _zn_ff(ctx: Context) -> MethodResult:
    # ZN's own gains, plus the feedforward as a user switching it on gets it (untuned defaults):
    # what the structure gives without tuning
    _needs_lines(ctx, "zn-ff")
    r = _zn(ctx)
    return r._replace(gains=r.gains | dict(FEEDFORWARD_DEFAULTS))


@register("zn-thesis")
def _zn_thesis(ctx: Context) -> MethodResult:
    # shares ZN's ultimate-gain search (steps 1-2 of the dissertation's variant)
    r = zn_thesis(ctx.exact, ctx.problem.form, ultimate=ctx.shared.get("ultimate"))
    return _baseline(ctx, r, ("ku", "tu_s"))


@register("simc")
def _simc(ctx: Context) -> MethodResult:
    r = simc(ctx.exact, ctx.problem.form)
    return _baseline(ctx, r, tuple(k for k in r if k not in ("gains", "evaluations")))


@register("grid")
def _grid(ctx: Context) -> MethodResult:
    o = ctx.options
    single = replicate(ctx.exact, 1, offset=ctx.replicas, **ctx.noise)
    r = grid_best(
        single,
        kp=o["kp_range"],
        ki=o["ki_range"],
        n=o["grid"],
        robust=ctx.robust,
        progress=ctx.progress,
        out=o["grid_out"],
    )
    # a pick on the grid's edge may be boxed in by the range, not best: flagged in its entry
    edges = [
        f"{name} {side}"
        for name, (lo, hi) in (("kp", o["kp_range"]), ("ki", o["ki_range"]))
        for side, bound in (("min", lo), ("max", hi))
        if abs(r["gains"][name] / bound - 1.0) < 1e-6
    ]
    info = {"on_range_bound": edges} if edges else {}
    work = r["evaluations"] * _evaluation_steps(ctx, 1)
    grid = r["grid"]
    points = zip(np.asarray(grid["objective"]).tolist(), _rows(grid["names"], grid["values"]), strict=True)
    gains, evaluations, more = _finally(ctx, r["gains"], [list(points)], info)
    return MethodResult(gains, r["evaluations"] + evaluations, work + more, info, {"grid": grid | {"pick": gains}})


def _rows(names, values) -> list:
    return [dict(zip(names, row, strict=True)) for row in np.asarray(values, dtype=float).tolist()]


def _finally(ctx: Context, searched: dict, groups, info: dict, instrument: bool = False):
    """The search's pick re-selected among its best points on fresh runs (`tuning.finalist`),
    where the options ask for finalists: (gains, exact evaluations, trajectory-steps); ``info``
    gets the finalists and the search's own pick."""
    keep = ctx.options.get("finalists", 0)
    if not keep:
        return searched, 0, 0
    t0 = time.perf_counter()
    fresh = fresh_runs(ctx.select, ctx.replicas, noise=ctx.noise)
    names = next(iter(g for group in groups for _, g in group), {})
    gains, final = final_pick(fresh, groups, robust=ctx.robust, keep=keep, incumbent=_incumbent(ctx, names))
    info["final"] = final | {"search_pick": dict(searched), "wall_s": time.perf_counter() - t0}
    ran = max(keep, len(final["finalists"])) if final["finalists"] else 0  # padded to ``keep`` points
    return gains, len(final["finalists"]), ran * _evaluation_steps(ctx, fresh.replicas, instrument=instrument)


def _incumbent(ctx: Context, names) -> dict | None:
    """ZN-PI's loop in the search's settings ``names``: its gains, the feedforward off (gain 0),
    every other setting the problem's own; None where the vector cannot hold it (a tuned Q_eff,
    or a ZN gain the search does not set) or ZN cannot tune the instrument."""
    if not names or "q_effective" in names:
        return None
    try:
        zn_gains = {k: float(v) for k, v in _zn(ctx).gains.items() if float(v) != 0.0}
    except aj.ParameterError:  # ZN finds no ultimate gain on this instrument: no manual loop to beat
        return None
    if not set(zn_gains) <= set(names):
        return None
    off = {"ff_gain": 0.0}
    return {n: zn_gains.get(n, off.get(n, float(getattr(ctx.exact.control, n)))) for n in names}


def _gradient(ctx: Context, start: dict, history: str, screened: dict | None = None) -> MethodResult:
    """A raced gradient tuner from ``start``, or with ``screened`` (`tuning.screen.screen`'s) its
    chains from the screen's best points, whose confirmed scores join the final pick's candidates."""
    o = ctx.options
    origins, groups, n_screen, screen_work = None, [], 0, 0
    if screened is not None:
        kept = [g for _, g in screened["kept"]]
        origins = [kept[k % len(kept)] for k in range(o["starts"])]
        groups = [screened["kept"]]
        n_screen = screened["evaluations"]
        keep = len(screened["kept"])
        screen_work = (n_screen - keep) * _evaluation_steps(ctx, 1) + keep * _evaluation_steps(ctx, ctx.select.replicas)
    # the smoothing gradient runs the exact model only: no surrogate to engage (~4 s)
    smooth = None if o["gradient"] == "smoothing" else prepare(ctx.problem, mode="smooth")
    tuned = raced(
        smooth,
        ctx.select,
        start,
        starts=o["starts"],
        steps=o["steps"],
        learning_rate=o["learning_rate"],
        robust=ctx.robust,
        progress=ctx.progress,
        truncate=o["truncate"],
        gradient=o["gradient"],
        seed=o.get("seed", 0),
        deadline=o.get("deadline"),
        race_fraction=o.get("race_fraction", RACE_FRACTION),
        origins=origins,
        stall=o.get("stall") or None,
        directions=o.get("directions", SMOOTHING_DIRECTIONS),
        race_directions=o.get("race_directions"),
    )
    n_eval = tuned.evaluations["gradients"] + tuned.evaluations["exact"]
    instrument = "q_effective" in start
    work = n_eval * _evaluation_steps(ctx, ctx.select.replicas, instrument=instrument) + screen_work
    n_eval += n_screen
    info = {"chains": list(tuned.chains)} if tuned.chains else {}  # each raced chain's best, for the record
    if screened is not None:
        info["screen"] = {"points": n_screen - len(groups[0]), "best": groups[0][0][0], "wall_s": screened["wall_s"]}
    if o.get("deadline") is not None or o.get("stall"):  # what the time budget or a stall left of the plan
        info["iterations"] = [len(tuned.history), o["steps"]]  # the winning path's, run and planned
    gains, more_eval, more = _finally(ctx, tuned.gains, [*tuned.points, *groups], info, instrument)
    return MethodResult(gains, n_eval + more_eval, work + more, info, {history: tuned.history})


@register("grad")
def _grad(ctx: Context) -> MethodResult:
    return _gradient(ctx, dict(ctx.options["start"]), "history")


@register("grad-ff")
def _grad_ff(ctx: Context) -> MethodResult:
    # starts where zn-ff stands (ZN-PI's gains, the untuned feedforward, a lead to be tuned in log
    # space) and shapes feedback and feedforward together: what tuning adds over the structure
    _needs_lines(ctx, "grad-ff")
    feedback = {k: v for k, v in _zn(ctx).gains.items() if k in ("kp", "ki")}
    grid = ctx.shared.get("grid")
    if ctx.problem.objective == "topography" and grid is not None:
        # a topography tune keeps the tip off the sample no longer than under ZN-PI: ZN-PI's own
        # point sits on that bound's edge, where the penalty's slope swamps the error's (measured
        # on a measured image: grad-ff from there ended level with ZN-PI). It starts from the
        # grid's pick instead, where the grid ran before it
        best = int(np.argmin(grid["objective"]))
        feedback = grid.get("pick") or dict(zip(grid["names"], np.asarray(grid["values"])[best].tolist(), strict=True))
    start = dict(ctx.options["start"]) | feedback | FF_START
    n = ctx.options.get("screen", 0)
    if not n:
        return _picked(_gradient(ctx, start, "history_ff"))
    t0 = time.perf_counter()
    cheap = replicate(ctx.exact, 1, offset=ctx.replicas, **ctx.noise)  # the grid's runs
    found = screen(
        cheap,
        ctx.select,
        start,
        n=n,
        keep=min(SCREEN_KEEP, n),
        seed=ctx.options.get("seed", 0),
        robust=ctx.robust,
        progress=ctx.progress,
    )
    return _picked(_gradient(ctx, start, "history_ff", found | {"wall_s": time.perf_counter() - t0}))


def _picked(r: MethodResult) -> MethodResult:
    # grad-ff's pick, for grad-adapt to start its flat set from
    return r._replace(parts=r.parts | {"grad_ff_pick": dict(r.gains)})


# grad-adapt's schedule starts with its midpoint at 2 nm of change from line to line: between the
# few angstroms the noise changes a line by and a 5 nm calibration edge that moved
ADAPT_START = {"adapt_height": 2e-9}


@register("grad-adapt")
def _grad_adapt(ctx: Context) -> MethodResult:
    # self-retuning gains (`afmjax.adaptation`): both sets start at grad-ff's pick (ZN-PI's gains
    # and the untuned feedforward where grad-ff did not run), and both sets and the schedule's
    # midpoint are tuned together over the problem's family
    _needs_lines(ctx, "grad-adapt")
    if not ctx.exact.spec.adapt:
        raise aj.ParameterError("methods", "grad-adapt", "a problem with adapt=True (the CLI sets it)")
    flat = ctx.shared.get("grad_ff_pick")
    if flat is None:
        zn_gains = {k: v for k, v in _zn(ctx).gains.items() if k in ("kp", "ki")}
        flat = dict(ctx.options["start"]) | zn_gains | FF_START
    flat = {k: float(v) for k, v in flat.items()}
    # the tall set starts equal to the flat one: the start is that fixed loop exactly (the schedule
    # blends two equal sets), a candidate of the final pick, so the schedule must earn its place;
    # measured (with the first, height-scale schedule): started at the grid's feedback (ZN-PI's
    # gains on a tall family) it judged 0.55x ZN-PI where grad-ff's fixed loop judged 0.31x
    start = flat | {"kp_tall": flat["kp"], "ki_tall": flat["ki"], "ff_gain_tall": flat["ff_gain"]} | ADAPT_START
    return _gradient(ctx, start, "history_adapt")


@register("grad-q")
def _grad_q(ctx: Context) -> MethodResult:
    r = _gradient(ctx, dict(ctx.options["start"]) | {"q_effective": Q_START}, "history_q")
    return r._replace(parts=r.parts | {"grad_q_evaluations": r.evaluations})


def _cma(ctx: Context, factor: int) -> MethodResult:
    # CMA-ES searches grad-q's vector with grad-q's budget of exact evaluations (or a multiple)
    # grad-q's count when it ran; otherwise what it would use at most (smoothing: 2 K + 1 per iteration)
    iterations = raced_iterations(
        ctx.options["steps"], ctx.options["starts"], ctx.options.get("race_fraction", RACE_FRACTION)
    )
    per = 2 * SMOOTHING_DIRECTIONS + 1 if ctx.options["gradient"] == "smoothing" else None
    fallback = iterations * per if per else iterations + -(-iterations // 3) + 1
    budget = ctx.shared.get("grad_q_evaluations", fallback) * factor
    found = cma_tune(
        ctx.select,
        dict(ctx.options["start"]) | {"q_effective": Q_START},
        evaluations=int(budget),
        robust=ctx.robust,
        progress=ctx.progress,
        seed=ctx.options.get("seed", 0),
    )
    work = found.evaluations * _evaluation_steps(ctx, ctx.select.replicas, instrument=True)
    return MethodResult(found.gains, found.evaluations, work, {}, {f"cma_history_{factor}x": found.history})


@register("cma")
def _cma_1x(ctx: Context) -> MethodResult:
    return _cma(ctx, 1)


@register("cma-4x")
def _cma_4x(ctx: Context) -> MethodResult:
    return _cma(ctx, 4)


METHODS = tuple(REGISTRY)
FEEDFORWARD_METHODS = ("zn-ff", "grad-ff", "grad-adapt")
ADAPT_METHODS = ("grad-adapt",)  # methods that need the problem's ``adapt``
LOOP_PREFIX = "loop:"
# what a loop file's [loop] table may set that the judge applies to the problem's loop (its
# numeric settings); the structure (form, estimator, anti-windup, ...) must be the problem's
LOOP_GAINS = ("kp", "ki", "kii", "kd", "lockin_bandwidth", "derivative_tau", "ff_gain", "ff_lead", "ff_bandwidth")
LOOP_GAINS += ("kp_tall", "ki_tall", "ff_gain_tall", "adapt_height", "adapt_width")  # with ``adapt = true``


def loop_method(path: str, problem: Problem) -> tuple[str, Callable[[Context], MethodResult]]:
    """The method ``loop:PATH`` of a comparison: the loop file's gains (`afmjax.read_loop`),
    judged on the problem's instrument like every pick, with no search (0 evaluations); its label
    'loop-STEM'. The file's controller form, estimator and set-point must be the problem's (they
    are the problem), and feedforward gains need a problem over lines; Q-control
    (``q_effective``) comes with it. A bad file is a `ParameterError` naming ``--methods``."""
    loop = aj.read_loop(path, flag="--methods loop:")
    spec = f"{LOOP_PREFIX}{path}"
    for key, want in (("form", problem.form), ("estimator", problem.estimator), ("setpoint", problem.setpoint)):
        have = loop.loop.get(key, {"estimator": "lockin", "setpoint": 0.9}.get(key))
        same = abs(have - want) <= 1e-6 if key == "setpoint" else have == want  # a file holds float32's digits
        if not same:
            raise aj.ParameterError("--methods", spec, f"a loop file with the problem's {key} {want} (it has {have})")
    if loop.loop.get("adapt", False) and not problem.adapt:
        raise aj.ParameterError("--methods", spec, "a problem with adapt=True for its self-retuning gains")
    gains = {k: float(v) for k, v in loop.loop.items() if k in LOOP_GAINS}
    if any(k.startswith("ff_") for k in gains) and problem.lines < 2:
        raise aj.ParameterError("--methods", spec, "a problem over >= 2 lines (--lines N) for its feedforward")
    if loop.q_effective is not None:
        gains["q_effective"] = float(loop.q_effective)
    label = "loop-" + os.path.splitext(os.path.basename(path))[0]

    def judged_as_given(ctx: Context) -> MethodResult:
        return MethodResult(dict(gains), 0, 0, {"loop_file": path}, {})

    return label, judged_as_given
