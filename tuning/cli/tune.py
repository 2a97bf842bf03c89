"""``afmjax tune``: tune the Z-loop gains with every method and judge them all in exact mode.

A thin layer over `tuning.compare`; with ``--out`` it writes ``results.json`` and the plots,
and a rerun of the same command resumes from the methods already finished.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

import afmjax as aj
from afmjax.cli.app import Command

from ..autotune import RACE_FRACTION
from ..compare import DEFAULT_METHODS, LINE_METHODS, METHODS, check_force_bound
from ..finalist import FINAL_REPLICAS, FINALISTS, RESOLVE_Z
from ..methods import ADAPT_METHODS, DIRECTIONS, LOOP_PREFIX, STALL, search_defaults
from ..problem import surface_labels
from . import options
from .dry_run import dry_run, family_text


def add_arguments(p):
    """The flags of ``afmjax tune``."""
    options.add_problem_flags(p, lines=4)
    options.add_sample_flags(p)
    p.add_argument(
        "--methods",
        default=None,
        help=f"comma separated: {', '.join(METHODS)} (default {','.join(LINE_METHODS)} over several lines, "
        f"{','.join(DEFAULT_METHODS)} over one); loop:FILE.toml judges your own loop file's gains beside them, on "
        "the same runs (as loop-FILE)",
    )
    p.add_argument("--grid", type=int, default=12, help="grid points per axis for 'grid' (default 12)")
    p.add_argument("--kp-range", default="0.1,30", help="Kp range of the grid MIN,MAX (default 0.1,30)")
    p.add_argument(
        "--ki-range",
        default="auto",
        help="Ki range of the grid MIN,MAX [1/s] (default auto: 1e3,1e6 on the tapping lever, scaled by its amplitude "
        "time constant 2Q/w over the lever's; a pick on a range's bound is flagged)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="gradient iterations at most (default 12 over several lines, after grad-ff's screen; 24 on one line)",
    )
    p.add_argument(
        "--learning-rate",
        type=float,
        default=None,
        help="Adam step on log gains (default 0.3 over several lines, refining from grad-ff's screen; 1.0 on one line)",
    )
    p.add_argument(
        "--starts",
        type=int,
        default=2,
        help="gradient tuner chains, each on its own random directions, racing --race-fraction of --steps; the best "
        "goes on (default 2)",
    )
    p.add_argument(
        "--race-fraction",
        type=float,
        default=RACE_FRACTION,
        help="the fraction of --steps the chains race before the best goes on alone (default a third; 1: every "
        "chain runs all the steps); the final pick chooses among every chain's best points (--finalists)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the gradient tuners' and CMA-ES's random seed: another seed, another search path (default 0)",
    )
    p.add_argument(
        "--start",
        default=None,
        help="gradient start: KP,KI or NAME=VALUE,... over any loop setting, e.g. kp=1,ki=1e4,kd=1e-7 "
        "(default kp=1,ki=1e4,lockin_bandwidth=2e4 on the tapping lever, Ki scaled like the grid's range on "
        "another; grad-q adds q_effective=50; grad-ff starts at ZN-PI's kp, ki with "
        "ff_gain=0.2,ff_lead=2e-5,ff_bandwidth=2e4)",
    )
    p.add_argument(
        "--truncate-periods",
        type=float,
        default=20.0,
        help="backpropagate through segments of this many periods (default 20; 0: the whole run)",
    )
    p.add_argument(
        "--replicas",
        type=int,
        default=32,
        help="runs per surface, each slightly perturbed, for the judged (exact) objectives: mean, "
        "standard error and paired intervals (default 32; a single run's ISE scatters by 20-50 %%)",
    )
    p.add_argument(
        "--gradient",
        default="smoothing",
        help="the gradient tuners' derivative: smoothing (default: antithetic Gaussian smoothing of the exact "
        "objective, 4 directions of 0.1 in log units), reverse or forward (AD through the smooth surrogate, "
        "truncated; forward: a jvp per setting)",
    )
    p.add_argument(
        "--select-replicas",
        type=int,
        default=8,
        help="runs per surface that the grid-free tuners (grad, grad-q, cma) select on, disjoint from the judging "
        "ones (default 8)",
    )
    p.add_argument(
        "--finalists",
        type=int,
        default=FINALISTS,
        help=f"the grid and the gradient tuners re-select among their this many best points on {FINAL_REPLICAS} "
        f"fresh runs per surface that neither selection nor judging uses (default {FINALISTS}; 0: the search's own "
        "best)",
    )
    p.add_argument(
        "--screen",
        type=int,
        default=None,
        help="grad-ff first scores this many points of its search box (ZN-PI's point x/÷ 8) on one run per surface "
        "and starts its chains from the best, confirmed on the selecting runs (0: from ZN-PI's point; default 128)",
    )
    p.add_argument(
        "--stall",
        type=int,
        default=None,
        help="a gradient chain ends after this many iterations without a new best on its selecting runs "
        f"(0: it runs its --steps; default {STALL} over several lines, 0 on one)",
    )
    p.add_argument(
        "--directions",
        type=int,
        default=None,
        help="the smoothing gradient's antithetic pairs per iteration: 2 K + 1 exact evaluations each "
        f"(default {DIRECTIONS})",
    )
    p.add_argument(
        "--race-directions",
        type=int,
        default=None,
        help="the antithetic pairs of the raced chains' iterations, so that more chains race at the cost of fewer "
        "(default: --directions)",
    )
    p.add_argument(
        "--out",
        help="folder for the plots and results.json; finished methods are kept there and a "
        "rerun of the same command resumes",
    )
    p.add_argument(
        "--max-dissipation-aj",
        type=float,
        help="the sample budget: the most energy [aJ] the sample may take per drive period on any surface; "
        "tuners keep to it and a pick over it is marked (default: what ZN-PI's loop gives on the instrument "
        "without Q-control, its largest surface)",
    )
    p.add_argument(
        "--max-force-nn",
        type=float,
        help="the most contact force [nN] on any surface, kept to and marked like the dissipation; only with "
        "the contact resolved (--impact none: with the impact law the contact is an impulse)",
    )
    p.add_argument(
        "--no-references",
        action="store_true",
        help="do not re-tune ZN-PI and the PI grid at a Q-controlled pick's Q_eff (its ratio is then to ZN-PI "
        "on the instrument without Q-control only)",
    )
    p.add_argument(
        "--no-held-out",
        action="store_true",
        help="do not judge the picks on held-out conditions (the same line at twice the speed, another square "
        "wave, fresh noise streams)",
    )
    p.add_argument(
        "--time-budget",
        type=float,
        metavar="MIN",
        help="minutes the whole tune may take: the gradient tuners stop their iterations in time for the judging "
        "after them (the best so far kept; how many ran is in the table's record); see --dry-run for what fits",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print what the tune costs: its work, and its time on this machine from one calibrating round of the "
        "gradient tuner (compiled and run once: 1-2 min on the default problem); run nothing else",
    )
    p.add_argument(
        "--no-calibrate", action="store_true", help="with --dry-run: the work only, no calibrating round (instant)"
    )


def run(args) -> int:
    """Run ``afmjax tune`` on the parsed flags ``args``; returns the exit status."""
    from ..compare import compare

    problem = options.problem_from_flags(args)
    for name, value in search_defaults(problem).items():  # the defaults follow the problem's lines
        if getattr(args, name) is None:
            setattr(args, name, value)
    default = LINE_METHODS if problem.lines > 1 else DEFAULT_METHODS
    methods = list(default) if args.methods is None else [m for m in args.methods.split(",") if m]
    for m in methods:
        if m not in METHODS and not m.startswith(LOOP_PREFIX):
            raise aj.ParameterError("--methods", m, f"from {', '.join(METHODS)}, or loop:FILE.toml (your loop file)")
    kp_range = options.parse_range("--kp-range", args.kp_range)
    ki_range = None if args.ki_range == "auto" else options.parse_range("--ki-range", args.ki_range)
    start = None if args.start is None else options.parse_start(args.start)
    from afmjax.controllers import FORMS, Gains

    for name in start or ():
        if name in Gains._fields and name not in FORMS[problem.form]:
            raise aj.ParameterError(
                "--start", name, f"a gain of the {problem.form.upper()} controller ({', '.join(FORMS[problem.form])})"
            )
    if not (isinstance(args.grid, int) and 2 <= args.grid <= 256):
        raise aj.ParameterError("--grid", args.grid, "2 to 256 points per axis")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
    if not (isinstance(args.replicas, int) and 1 <= args.replicas <= 64):
        raise aj.ParameterError("--replicas", args.replicas, "1 to 64")
    if not (isinstance(args.select_replicas, int) and 1 <= args.select_replicas <= 64):
        raise aj.ParameterError("--select-replicas", args.select_replicas, "1 to 64")
    from ..autotune import GRADIENTS

    if args.gradient not in GRADIENTS:
        raise aj.ParameterError("--gradient", args.gradient, f"one of {', '.join(GRADIENTS)}")
    if set(ADAPT_METHODS) & set(methods) or any(_adaptive_file(m) for m in methods):
        problem = dataclasses.replace(problem, adapt=True)  # the loop can retune itself: judged alike
    gradient_methods = {"grad", "grad-q", "grad-ff", "grad-adapt"}
    if gradient_methods & set(methods) and not (isinstance(args.steps, int) and args.steps >= 1):
        raise aj.ParameterError("--steps", args.steps, "at least 1 gradient iteration (or leave grad out of --methods)")
    if not (np.isfinite(args.learning_rate) and args.learning_rate > 0):
        raise aj.ParameterError("--learning-rate", args.learning_rate, "a finite step > 0")
    if not (isinstance(args.starts, int) and 1 <= args.starts <= 16):
        raise aj.ParameterError("--starts", args.starts, "1 to 16 gradient tuner chains")
    if args.seed < 0:
        raise aj.ParameterError("--seed", args.seed, "a whole number >= 0")
    if not 0.0 < args.race_fraction <= 1.0:
        raise aj.ParameterError("--race-fraction", args.race_fraction, "a fraction of --steps in (0, 1]")
    if not (args.screen == 0 or 16 <= args.screen <= 4096):
        raise aj.ParameterError("--screen", args.screen, "0 (off) or 16 to 4096 points screened")
    if not 0 <= args.stall <= 64:
        raise aj.ParameterError("--stall", args.stall, "0 (off) or 1 to 64 iterations without a new best")
    if not 1 <= args.directions <= 32:
        raise aj.ParameterError("--directions", args.directions, "1 to 32 antithetic pairs per iteration")
    if args.race_directions is not None and not 1 <= args.race_directions <= 32:
        raise aj.ParameterError("--race-directions", args.race_directions, "1 to 32 antithetic pairs per iteration")
    if not 0 <= args.finalists <= 64:
        raise aj.ParameterError("--finalists", args.finalists, "0 to 64 points re-selected (0: off)")
    budget = args.max_dissipation_aj
    if budget is not None and not (np.isfinite(budget) and budget > 0):
        raise aj.ParameterError("--max-dissipation-aj", budget, "an energy > 0 aJ per period")
    force = args.max_force_nn
    check_force_bound(problem, force, "--max-force-nn")  # here too: before a dry run
    if args.time_budget is not None and not (np.isfinite(args.time_budget) and args.time_budget > 0):
        raise aj.ParameterError("--time-budget", args.time_budget, "minutes > 0")
    if args.dry_run:
        return dry_run(args, problem, methods, start)
    t0 = time.perf_counter()
    comp = compare(
        problem,
        methods=methods,
        replicas=args.replicas,
        robust=args.robust,
        grid=args.grid,
        kp_range=kp_range,
        ki_range=ki_range,
        grid_out=os.path.join(args.out, "grid") if args.out else None,
        start=start,
        steps=args.steps,
        learning_rate=args.learning_rate,
        starts=args.starts,
        race_fraction=args.race_fraction,
        seed=args.seed,
        truncate=args.truncate_periods or None,
        traces=bool(args.out),
        progress=not args.quiet,
        on_result=None if args.json else (lambda e: _print_row(e, surface_labels(problem), problem.objective)),
        out=args.out,
        replica_noise=args.replica_noise,
        temperature=args.temperature,
        detector_noise=args.replica_detector_fm * 1e-15,
        gradient=args.gradient,
        select_replicas=args.select_replicas,
        finalists=args.finalists,
        screen=args.screen,
        stall=args.stall,
        directions=args.directions,
        race_directions=args.race_directions,
        max_dissipation_aj=budget,
        max_force_nn=force,
        references=not args.no_references,
        held_out=not args.no_held_out,
        time_budget_s=None if args.time_budget is None else 60.0 * args.time_budget - _OUTSIDE_S,
    )
    if not args.json:
        _print_references(comp)
        _print_budget(comp, args, time.perf_counter() - t0)
    out = {
        "problem": options.problem_record(problem, args),
        "results": comp.results,
        "budget_aJ_per_period": comp.extra["budget_aJ_per_period"],
        "budget_force_nN": comp.extra["budget_force_nN"],
        "budget_probe_loss": comp.extra.get("budget_probe_loss"),
        "budget_corner_aJ_per_period": comp.extra.get("budget_corner_aJ_per_period"),
        "budget_corner_probe_loss": comp.extra.get("budget_corner_probe_loss"),
        "wall_s": time.perf_counter() - t0,
        "provenance": aj.provenance.provenance(argv=args.argv, params=comp.judge.params),
    }
    if args.out:
        out["loop_file"] = _write_loops(comp, problem, args.out)
        text = json.dumps(out, indent=2, default=float)
        aj.interrupt.write_atomic(os.path.join(args.out, "results.json"), text.encode())
        from ..plots import plot_tuning

        plot_tuning(out, comp.extra, comp.judge, args.out)
        for name in os.listdir(args.out):
            if name.endswith(".png"):
                aj.provenance.stamp_png(os.path.join(args.out, name), out["provenance"])
    if args.json:
        print(json.dumps(out, default=float))
    elif args.out:
        print(f"written: {args.out}/results.json, plots, loops/*.toml and loop.toml ({out['loop_file']['method']})")
    return 0


def _adaptive_file(method: str) -> bool:
    """Whether ``loop:FILE`` names a loop file with self-retuning gains (``adapt = true``)."""
    if not method.startswith(LOOP_PREFIX):
        return False
    return bool(aj.read_loop(method[len(LOOP_PREFIX) :], flag="--methods loop:").loop.get("adapt", False))


def _write_loops(comp, problem, folder):
    """Every method's loop as ``folder/loops/METHOD.toml`` and the best one within the sample
    budget (lowest objective) as ``folder/loop.toml``, for `afmjax simulate/image --loop`;
    returns {'file', 'method'} of the latter."""
    import dataclasses

    from afmjax.loopfile import write_loop

    from ..problem import instrument

    os.makedirs(os.path.join(folder, "loops"), exist_ok=True)
    base = aj.get_preset(problem.preset).params
    plain = aj.replace(instrument(problem), temperature=0.0, detector_noise=0.0)
    fit = [e for e in comp.results if e.get("within_budget", True)] or comp.results
    best = min(fit, key=lambda e: e["objective"])
    for e in comp.results:
        gains = dict(e["gains"])
        q = gains.pop("q_effective", None)
        control = dataclasses.replace(comp.judge.control, **gains)
        # a loop whose schedule is off (every method but grad-adapt) is written as the fixed loop it is
        spec = comp.judge.spec
        spec = spec if gains.get("adapt_height", 0.0) > 0 else dataclasses.replace(spec, adapt=False)
        unit = "nm^2 (topography)" if problem.objective == "topography" else "nm^2 s"
        note = f"afmjax tune: method {e['method']}, objective {e['objective']:.4g} {unit}"
        kw = dict(preset=problem.preset, params=plain, base=base, q_effective=q, drive_limit=problem.drive_limit)
        paths = [os.path.join(folder, "loops", f"{e['method']}.toml")]
        if e is best:
            paths.append(os.path.join(folder, "loop.toml"))
        for path in paths:
            write_loop(path, control, spec, comment=note, **kw)
    return {"file": os.path.join(folder, "loop.toml"), "method": best["method"]}


def topography_note(entry: dict, objective: str) -> str | None:
    """The line under a pick of an ISE tune that beats ZN-PI's ISE while its topography is
    resolvably worse (the interval of its paired ratio above 1), else None. While the tip is off
    the sample the amplitude error is capped at A_f - A_r, so the ISE stops counting how far the
    base has run away (measured on a soft lever: 0.297x ZN-PI's ISE at 5.08x its topography)."""
    ci = entry.get("topography_ratio_to_zn_ci95")
    if objective != "ise" or entry["method"] == "zn" or ci is None or not entry.get("ratio_to_zn", 1.0) < 1.0:
        return None
    if not ci[0] > 1.0:
        return None
    return (
        f"{'':10} ^ its topography {entry['topography_ratio_to_zn']:.3g} [{ci[0]:.3g}, {ci[1]:.3g}] x ZN-PI's: the "
        "amplitude error is capped while the tip is off; --objective topography tunes what the image shows"
    )


def _print_row(entry, surfaces, objective="ise"):
    if not hasattr(_print_row, "header"):
        columns = " ".join(f"{s + ' ISE':>11} {'x ZN':>5}" for s in surfaces)
        print(
            f"{'method':10} {'Kp':>8} {'Ki [1/s]':>9} {'f_c kHz':>7} {'Q_eff':>5} {'objective +- se':>20} "
            f"{'x ZN [95 % CI]':>24} {columns} {'aJ/per':>7} {'Gsteps':>6} {'wall s':>6}"
        )
        _print_row.header = True
    g = entry["gains"]
    # 3 significant digits: a ratio of 0.0188 is not 0.02
    per = " ".join(
        f"{entry['surfaces'][s]['ise_nm2_s']:11.4g} {entry['surfaces'][s].get('ratio_to_zn', np.nan):5.3g}"
        for s in surfaces
    )
    obj = f"{entry['objective']:9.4g} +- {entry['objective_se']:<7.2g}"
    ci = entry.get("ratio_to_zn_ci95", (np.nan, np.nan))
    ratio = f"{entry.get('ratio_to_zn', np.nan):5.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"
    bw = g.get("lockin_bandwidth", np.nan) / 1e3
    q = g.get("q_effective", np.nan)
    # the sample's largest dissipation over the surfaces; '*': over the sample budget
    diss = max(v["dissipation_aJ_per_period"] for v in entry["surfaces"].values())
    mark = "*" if not entry.get("within_budget", True) else " "
    print(
        f"{entry['method']:10} {g.get('kp', 0):8.4g} {g.get('ki', 0):9.4g} {bw:7.3g} {q:5.3g} {obj} {ratio:>24} "
        f"{per} {diss:6.3g}{mark} {entry['trajectory_steps'] / 1e9:6.3g} {entry['wall_s']:6.1f}",
        flush=True,
    )
    if entry.get("on_range_bound"):
        print(
            f"{'':10} ^ on the grid's range bound ({', '.join(entry['on_range_bound'])}): widen --kp-range/--ki-range"
        )
    note = topography_note(entry, objective)
    if note:
        print(note)
    final = entry.get("final") or {}
    if final.get("incumbent") is not None and final.get("picked") == final["incumbent"]:
        m = final.get("margin")
        by = (
            f" by a resolved margin (the best by {-m['mean']:.3g} +- {m['se']:.3g} a run, < {RESOLVE_Z:g} se)"
            if m and m["mean"] < 0
            else ""
        )
        print(f"{'':10} ^ ZN-PI's loop: no point of the search beat it{by} on the final pick's fresh runs")


def _print_references(comp):
    """The sample budget, and each Q-controlled pick against the better ZN-PI and the grid on its instrument."""
    force = comp.extra.get("budget_force_nN")
    also = f" and {force:.4g} nN peak force" if force is not None else ""
    loss = comp.extra.get("budget_probe_loss")
    also += f", the tip off the sample {100 * loss:.2g} % of the run at most" if loss is not None else ""
    print(f"sample budget {comp.extra['budget_aJ_per_period']:.4g} aJ per period{also} on any surface ('*': over it)")
    envelope = comp.judge.problem.envelope
    if envelope is not None:
        print(
            f"the tuners selected on the problem and its envelope's corner ({envelope[0]:g}x the speed, "
            f"{envelope[1]:g}x the heights); judged on the problem alone"
        )
        corner = comp.extra.get("budget_corner_aJ_per_period")
        if corner is not None:
            print(f"the corner's sample budget {corner:.4g} aJ per period (ZN-PI's there, or the one given)")
    family = comp.judge.problem.family
    if family is not None:
        print(f"every run its own specimen, drawn from the family {family_text(family)}; held out lies beyond it")
    held = [e for e in comp.results if "ratio_to_zn" in e.get("held_out", {})]
    if held:
        h = held[0]["held_out"]
        print(f"held out: {', '.join(h['surfaces'])} at {h['scan_speed_m_s'] * 1e6:.3g} um/s, fresh noise streams")
    for e in held:
        h = e["held_out"]
        lo, hi = h["ratio_to_zn_ci95"]
        diss = max(h["surfaces_dissipation_aJ_per_period"])
        topo = ""
        if "topography_ratio_to_zn" in h:
            t_lo, t_hi = h["topography_ratio_to_zn_ci95"]
            topo = f", topography x ZN-PI {h['topography_ratio_to_zn']:.3g} [{t_lo:.3g}, {t_hi:.3g}]"
        print(
            f"  {e['method']:10} x ZN-PI {h['ratio_to_zn']:.3g} [{lo:.3g}, {hi:.3g}]{topo}, "
            f"sample {diss:.3g} aJ per period"
        )
    for e in comp.results:
        if "zn_reference" not in e:
            continue
        ci = lambda key, e=e: "[{:.3g}, {:.3g}]".format(*e[key + "_ci95"])  # noqa: E731
        print(
            f"{e['method']} at Q_eff {e['gains']['q_effective']:.3g}: x ZN-PI {e['ratio_to_zn']:.3g} "
            f"{ci('ratio_to_zn')} (the better one: {e['zn_reference'].replace('_', ' ')}); "
            f"x ZN-PI without Q-control {e['ratio_to_zn_plain']:.3g} {ci('ratio_to_zn_plain')}, "
            + (
                f"x ZN-PI re-tuned at Q_eff {e['ratio_to_zn_same_q']:.3g} {ci('ratio_to_zn_same_q')}, "
                if e.get("ratio_to_zn_same_q") is not None
                else "ZN-PI found no ultimate gain at Q_eff, "
            )
            + f"x PI grid at Q_eff {e['ratio_to_grid_same_q']:.3g} {ci('ratio_to_grid_same_q')}"
        )


# what a tune spends outside the comparison that a --time-budget plans: the process's start-up
# before it and the plots and loop files after it (measured: a budget of 8 min without this
# allowance ended 17 s late)
_OUTSIDE_S = 20.0


def _print_budget(comp, args, wall):
    """With --time-budget: the time used and what the budget left of each gradient tuner's iterations."""
    if args.time_budget is None:
        return
    cut = [
        f"{e['method']} ran {e['iterations'][0]} of {e['iterations'][1]} iterations"
        for e in comp.results
        if "iterations" in e
    ]
    print(f"time budget {args.time_budget:g} min: used {wall / 60:.2f} min" + ("; " + ", ".join(cut) if cut else ""))


COMMAND = Command("tune", "tune the gains with every method and compare them in exact mode", add_arguments, run)
