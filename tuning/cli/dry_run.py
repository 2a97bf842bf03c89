"""``afmjax tune --dry-run``: what a tune costs, its work and, from one calibrating round of the
gradient tuner, its time on this machine; nothing else runs."""

from __future__ import annotations

import dataclasses
import json

from ..family import family_dict
from ..finalist import FINAL_REPLICAS
from ..problem import envelope_problem
from . import options

__all__ = ["dry_run", "family_text"]


# per trajectory-step, a judged evaluation's or a grid chunk's batch (96, 192 runs) against the
# tuner's (216 and more): measured 47 against 30 ns at 108 and 216 runs (`experiments/bench_step.py`)
_SMALLER_BATCH = 1.5
GRADIENT_METHODS = ("grad", "grad-q", "grad-ff")


def _calibrate(args, problem, methods, start) -> dict:
    """One iteration of the smoothing tuner timed on this machine (`tuning.autotune.time_rounds`)
    on the tune's selecting runs, for the first gradient method of ``methods`` (its settings: the
    program's shape), and what the tune's parts then take (`_SMALLER_BATCH` for the batches
    that are not the tuner's)."""
    from ..autotune import race_length, time_rounds
    from ..methods import FF_START, Q_START, default_start
    from ..problem import evaluation_steps, prepare, replicate
    from ..screen import SCREEN_KEEP

    method = next(m for m in methods if m in GRADIENT_METHODS)
    first = default_start(problem) if start is None else dict(start)
    first |= {"q_effective": Q_START} if method == "grad-q" else {}
    first |= FF_START if method == "grad-ff" else {}
    noise = dict(
        noise=args.replica_noise, temperature=args.temperature, detector_noise=args.replica_detector_fm * 1e-15
    )
    exact = prepare(problem)
    select = replicate(exact, args.select_replicas, offset=args.replicas, **noise)
    t = time_rounds(
        select,
        first,
        starts=args.starts,
        robust=args.robust,
        seed=args.seed,
        directions=args.directions,
        race_directions=args.race_directions,
    )
    race = race_length(args.steps, args.starts, args.race_fraction)
    per_method = race * t["race_s"] + (args.steps - race) * t["single_s"]
    rate = t["single_s"] / t["trajectory_steps"]  # s per trajectory-step, the tuner's batch
    judged = evaluation_steps(replicate(prepare(dataclasses.replace(problem, envelope=None)), args.replicas, **noise))
    work = judged * len(methods) * (1.5 if not args.no_held_out else 1.0)  # held out: half the periods
    if "grid" in methods:
        work += args.grid**2 * evaluation_steps(exact, 1)
    if "grad-ff" in methods and args.screen:  # its screen: one run per surface, the best again on the selecting runs
        work += args.screen * evaluation_steps(exact, 1) + SCREEN_KEEP * evaluation_steps(exact, args.select_replicas)
    # the final picks: each searching method's finalists on FINAL_REPLICAS fresh runs per surface
    searching = sum(m in GRADIENT_METHODS or m == "grid" for m in methods)
    work += searching * args.finalists * evaluation_steps(exact, FINAL_REPLICAS)
    rest = work * rate * _SMALLER_BATCH
    gradient = per_method * sum(m in GRADIENT_METHODS for m in methods)
    return {
        "calibrated_on": method,
        "iteration_s": t["single_s"],
        "race_iteration_s": t["race_s"],
        "compile_s": t["compile_s"],
        "ns_per_trajectory_step": rate * 1e9,
        "gradient_s": gradient,
        "rest_s": rest,
        # tracing and compiling the tune's ~6 programs (the tuner's two, the judge's, the held-out
        # judge's, the grid's, ZN's), each about the size of the tuner's: none with the cache warm
        "total_warm_s": gradient + rest,
        "total_cold_s": gradient + rest + 3.0 * t["compile_s"],
    }


def family_text(family) -> str:
    """The family's ranges as the ``--family`` flag writes them."""
    return ",".join(f"{axis}={lo:g}:{hi:g}" for axis, (lo, hi) in family_dict(family).items())


def dry_run(args, problem, methods, start) -> int:
    """Print (or with ``--json`` write) the tune's work and expected time; returns 0."""
    judge = options.tracking_estimate(problem, len(problem.surfaces) * args.replicas)
    parts = {"judged_evaluation": judge.as_dict(), "family": family_dict(problem.family)}
    # the tuners' selecting runs, the envelope's corner besides (`tuning.problem.envelope_problem`)
    selected = [problem] if problem.envelope is None else [problem, envelope_problem(problem)]
    if problem.envelope is not None:
        corner = options.tracking_estimate(selected[1], len(problem.surfaces) * args.select_replicas)
        parts["envelope"] = {"factors": list(problem.envelope)} | corner.as_dict()
    if "grid" in methods:
        grid = [options.tracking_estimate(p, 64 * len(problem.surfaces)) for p in selected]  # chunks of 64 points
        parts["grid"] = (
            grid[0]
            ._replace(
                trajectories=args.grid**2 * len(problem.surfaces) * len(selected),
                seconds=sum(g.seconds for g in grid) * -(-(args.grid**2) // 64),
            )
            .as_dict()
        )
    calibrate = not args.no_calibrate and args.gradient == "smoothing" and set(GRADIENT_METHODS) & set(methods)
    if calibrate:
        parts["calibration"] = _calibrate(args, problem, methods, start)
    if args.json:
        print(json.dumps({"dry_run": parts, "methods": methods}))
        return 0
    print(f"afmjax tune (dry run): {len(methods)} methods, each judged on {judge.describe()}")
    if "envelope" in parts:
        e = parts["envelope"]
        print(
            f"  envelope {e['factors'][0]:g}x the speed, {e['factors'][1]:g}x the heights: every selecting "
            f"evaluation also runs its corner ({e['trajectories']} trajectories, ~{e['seconds']:.3g} s more)"
        )
    if problem.family is not None:
        print(f"  family: every run its own specimen, {family_text(problem.family)}")
    if "grid" in parts:
        g = parts["grid"]
        print(f"  grid: {args.grid}^2 points, {g['trajectories']} trajectories, ~{g['seconds']:.3g} s")
    if "grad-ff" in methods and args.screen:
        print(
            f"  grad-ff's screen: {args.screen} points on one run per surface, the best 8 again on the selecting runs"
        )
    if {"grad", "grad-q", "grad-ff"} & set(methods):
        if args.gradient == "smoothing":
            from ..autotune import race_length, raced_iterations

            race, total = (
                race_length(args.steps, args.starts, args.race_fraction),
                raced_iterations(args.steps, args.starts, args.race_fraction),
            )
            print(
                f"  gradient tuners: up to {total} iterations ({args.starts} chains of {args.steps}"
                + (f", racing {race} before the best goes on alone" if race < args.steps else "")
                + f"), each {2 * args.directions + 1} exact evaluations on {args.select_replicas} replicas per surface "
                "(one vmapped call)" + (f"; a chain ends after {args.stall} without a new best" if args.stall else "")
            )
            if calibrate:
                c = parts["calibration"]
                print(
                    f"  on this machine ({c['calibrated_on']}'s iteration compiled in {c['compile_s']:.3g} s and run): "
                    f"an iteration {c['iteration_s']:.3g} s (racing {args.starts} chains: {c['race_iteration_s']:.3g} "
                    f"s), {c['ns_per_trajectory_step']:.3g} ns a trajectory-step"
                )
                print(
                    f"  expected: gradient tuners ~{c['gradient_s']:.0f} s, the grid, ZN and the judging "
                    f"~{c['rest_s']:.0f} s: ~{c['total_warm_s'] / 60:.2g} min with the compile cache warm, "
                    f"~{c['total_cold_s'] / 60:.2g} min cold (rough: +-30 %); --time-budget MIN cuts the gradient "
                    "iterations to fit"
                )
        else:
            print(
                f"  gradient tuners: up to {args.steps} iterations, each a value and gradient (measured 5-10x a "
                "forward evaluation) and, every third, an exact evaluation"
            )
    return 0
