"""The default tune's grad-ff pick over seeds: the search's own best and the final pick on fresh runs.

    python experiments/tune_seeds.py [--seeds 0,1,2,3,4] [--args "..."]

Each seed runs `afmjax tune`'s problem and search (its flags parsed as the CLI parses them,
``--args`` added: the problem's flags, --steps, --starts, --race-fraction, --finalists, --screen,
--learning-rate, --stall, --select-replicas, --directions, --race-directions) with methods zn and grad-ff, in this
process: ZN-PI first (the sample budget and grad-ff's start), then grad-ff, whose search does not
depend on the grid or zn-ff (on the ISE objective), so its pick is the default tune's. Each pick is
judged as the tune judges it (32 runs per surface, paired to ZN-PI; held out: twice the speed,
another square, fresh noise). The search's own best (before `tuning.finalist.final_pick`) is judged
on the same runs, so both selections of one search path sit side by side. Prints a row per seed and
the spread over seeds (median, max / median - 1), and writes results/tune_seeds.json with the
machine and versions after every seed, each seed's search path with it (every iteration's value,
the work), to judge a stopping rule on afterwards (`experiments/stall_rule.py`).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

import numpy as np
from machine import machine_info, results_path, save_record

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

sys.path.insert(0, os.path.dirname(__file__))


def _judged(zn_runs, runs, robust="mean"):
    from tuning.stats import paired_ratio

    r = paired_ratio(runs, zn_runs, robust=robust)
    return {"ratio": float(r["robust"]), "ci95": [float(v) for v in r["robust_ci"]]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4", help="comma separated (default 0,1,2,3,4)")
    ap.add_argument("--args", default="", help="further flags of afmjax tune, quoted (default: none)")
    ap.add_argument("--record", default=results_path("tune_seeds.json"))
    ap.add_argument(
        "--resume",
        action="store_true",
        help="keep the seeds the record already holds (run with the same --args) and run only the others",
    )
    ap.add_argument(
        "--screen-span",
        type=float,
        default=None,
        help="the screen's box half-width, a factor about the start (default tuning.screen.SCREEN_SPAN); "
        "an experiment's setting, not the CLI's",
    )
    args = ap.parse_args(argv)

    import afmjax as aj

    aj.devices.use_host_cores()
    import tuning

    if args.screen_span is not None:  # grad-ff's screen over a wider (or narrower) box
        import functools

        import tuning.methods

        tuning.methods.screen = functools.partial(tuning.methods.screen, span=args.screen_span)
    from tuning.cli import options
    from tuning.cli import tune as tune_cli
    from tuning.objective import METRICS
    from tuning.problem import DETECTOR_NOISE, held_out_problem, prepare, replicate

    parser = argparse.ArgumentParser()
    tune_cli.add_arguments(parser)
    flags = parser.parse_args(shlex.split(args.args))
    problem = options.problem_from_flags(flags)
    noise = dict(noise="instrument", temperature=300.0, detector_noise=DETECTOR_NOISE)
    held = replicate(prepare(held_out_problem(problem)), 32, **noise, seed=1)
    topo = METRICS.index("topography_rmse_nm")
    rows, zn_held = [], None
    record = {"machine": machine_info("optax"), "settings": vars(args), "rows": rows}
    if args.resume and os.path.exists(args.record):
        with open(args.record) as fh:
            old = json.load(fh)
        if old["settings"].get("args", "") != args.args:
            sys.exit(f"error: {args.record} was run with --args {old['settings'].get('args')!r}, not {args.args!r}")
        rows += [r for r in old["rows"] if str(r["seed"]) in args.seeds.split(",")]
        record["machines"] = [old["machine"], *old.get("machines", [])]  # where the kept seeds ran
    for seed in (int(s) for s in args.seeds.split(",") if s):
        if any(r["seed"] == seed for r in rows):
            continue
        t0 = time.perf_counter()
        how = dict(steps=flags.steps, starts=flags.starts, race_fraction=flags.race_fraction, finalists=flags.finalists)
        how |= dict(screen=flags.screen, learning_rate=flags.learning_rate, stall=flags.stall)
        how |= dict(select_replicas=flags.select_replicas, directions=flags.directions)
        how |= dict(race_directions=flags.race_directions)
        comp = tuning.compare(problem, methods=("zn", "grad-ff"), seed=seed, progress=False, **how)
        wall = time.perf_counter() - t0
        zn, ff = comp.results
        zn_runs = comp.extra["runs"]["zn"]
        if zn_held is None:
            zn_held = tuning.evaluate(held, zn["gains"]).runs
        search = ff["final"]["search_pick"]
        judged = tuning.evaluate(comp.judge, search).runs
        held_search = tuning.evaluate(held, search).runs
        row = {
            "seed": seed,
            "wall_s": wall,
            "grad_ff_wall_s": ff["wall_s"],
            "final": {
                "gains": ff["gains"],
                "ratio": ff["ratio_to_zn"],
                "ci95": ff["ratio_to_zn_ci95"],
                "held_out": ff["held_out"]["ratio_to_zn"],
                "held_out_ci95": ff["held_out"]["ratio_to_zn_ci95"],
                "within_budget": ff["within_budget"],
                "topography": ff.get("topography_ratio_to_zn"),
                "picked": ff["final"]["picked"],
                "incumbent": ff["final"].get("incumbent"),
                "finalists": ff["final"]["finalists"],
            },
            # the search's path, for judging a stopping rule on it afterwards
            "path": {
                "history": [
                    {k: r.get(k) for k in ("iteration", "chain", "exact_objective")}
                    for r in comp.extra.get("history_ff", [])
                ],
                "chains": ff.get("chains"),
                "screen": ff.get("screen"),
                "evaluations": ff["evaluations"],
                "trajectory_steps": ff["trajectory_steps"],
            },
            "search": {
                "gains": search,
                **_judged(zn_runs, judged[:, :, 0]),
                "held_out": _judged(zn_held[:, :, 0], held_search[:, :, 0])["ratio"],
                "held_out_ci95": _judged(zn_held[:, :, 0], held_search[:, :, 0])["ci95"],
                "topography": _judged(comp.extra["topography_runs"]["zn"], judged[:, :, topo])["ratio"],
            },
        }
        rows.append(row)
        f, s = row["final"], row["search"]
        print(
            f"seed {seed}: final {f['ratio']:.3f} [{f['ci95'][0]:.3f}, {f['ci95'][1]:.3f}] held out {f['held_out']:.3f}"
            f" (finalist {f['picked']}); search {s['ratio']:.3f} held out {s['held_out']:.3f}; {wall:.0f} s",
            flush=True,
        )
        record["summary"] = summary(rows)
        save_record(args.record, record)
    for which, s in record["summary"].items():
        print(
            f"{which}: median {s['median']:.3f}, spread -{s['below']:.0%} / +{s['above']:.0%}, "
            f"held out worst {s['held_out_worst']:.3f}"
        )
    print(f"written: {args.record}")
    return 0


def summary(rows) -> dict:
    """Per selection ('final', 'search'): the median ratio over seeds, how far the lowest and the
    highest lie from it (fractions of the median), and the worst held-out ratio."""
    out = {}
    for which in ("final", "search"):
        r = np.asarray([row[which]["ratio"] for row in rows])
        h = np.asarray([row[which]["held_out"] for row in rows])
        med = float(np.median(r))
        out[which] = {
            "median": med,
            "below": float(1 - r.min() / med),
            "above": float(r.max() / med - 1),
            "held_out_median": float(np.median(h)),
            "held_out_worst": float(h.max()),
        }
    return out


if __name__ == "__main__":
    sys.exit(main())
