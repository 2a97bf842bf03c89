"""Does a coarser time step rank loops as the tuner's step does? A multi-fidelity check.

    python experiments/step_fidelity.py [--points 24] [--dt-ns 8,16] [--args "..."]

The default tune's problem (its flags parsed as `afmjax tune` parses them, ``--args`` added) is
prepared at each time step of ``--dt-ns``; grad-ff's screen points about ZN-PI's loop
(`tuning.screen.screen_points`, seed 0: ZN-PI's point first) are scored on the selecting runs
(8 per surface, the envelope's corner included, no budget) at every step, and at the first step
on 8 other runs (the noise floor: what a redraw of the runs alone moves). Prints, per case
against the first step on the selecting runs: the rank correlation of the objectives
(Spearman), the median and spread of the objective's ratio, the dissipation's ratio, which of
the finest step's best 8 points the coarse step also puts in its best 8, and the wall time;
writes results/step_fidelity.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
import time

import numpy as np

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

sys.path.insert(0, os.path.dirname(__file__))
from machine import machine_info, results_path, save_record  # noqa: E402


def _ranks(x):
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=24, help="screen points scored (default 24)")
    ap.add_argument("--dt-ns", default="8,16", help="time steps [ns], the reference first (default 8,16)")
    ap.add_argument("--args", default="", help="further flags of afmjax tune, quoted (default: none)")
    ap.add_argument("--record", default=results_path("step_fidelity.json"))
    args = ap.parse_args(argv)

    import tuning
    from tuning.baselines import zn
    from tuning.cli import options
    from tuning.cli import tune as tune_cli
    from tuning.methods import FF_START, default_start
    from tuning.objective import METRICS
    from tuning.problem import DETECTOR_NOISE, prepare, replicate
    from tuning.screen import screen_points
    from tuning.sweep import objectives

    parser = argparse.ArgumentParser()
    tune_cli.add_arguments(parser)
    problem = options.problem_from_flags(parser.parse_args(shlex.split(args.args)))
    noise = dict(noise="instrument", temperature=300.0, detector_noise=DETECTOR_NOISE)
    steps = [float(s) * 1e-9 for s in args.dt_ns.split(",") if s]
    zn_gains = zn(prepare(problem), problem.form)["gains"]
    start = default_start(problem) | {k: v for k, v in zn_gains.items() if k in ("kp", "ki")} | FF_START
    names, values = screen_points(start, n=args.points, seed=0)
    diss = METRICS.index("dissipation_aJ_per_period")
    rows, scores, heat = [], {}, {}
    # the noise floor first: the reference step on 8 other runs a surface, what a redraw alone moves
    cases = [(steps[0], 40, f"{steps[0] * 1e9:g}, other runs")] + [(dt, 32, f"{dt * 1e9:g}") for dt in steps]
    for dt, offset, label in cases:
        t0 = time.perf_counter()
        select = replicate(prepare(dataclasses.replace(problem, dt=dt)), 8, offset=offset, **noise)
        obj, metrics, _ = objectives(select, names, values, progress=False)
        scores[label] = obj
        heat[label] = np.max(metrics[..., diss], axis=1)  # the largest surface's
        rows.append({"dt": label, "wall_s": time.perf_counter() - t0, "objective": obj.tolist()})
        print(f"dt {label} ns: {rows[-1]['wall_s']:.1f} s", flush=True)
    ref = cases[1][2]
    top = set(np.argsort(scores[ref])[:8])
    print(
        f"{'dt ns':>16} {'spearman':>9} {'ratio median':>13} {'ratio range':>17} {'heat ratio':>11} {'top-8 kept':>10}"
    )
    for row, (_, _, dt) in zip(rows, cases, strict=True):
        ok = np.isfinite(scores[dt]) & np.isfinite(scores[ref])
        rho = float(np.corrcoef(_ranks(scores[dt][ok]), _ranks(scores[ref][ok]))[0, 1])
        ratio = scores[dt][ok] / scores[ref][ok]
        kept = len(top & set(np.argsort(scores[dt])[:8]))
        row |= {
            "spearman": rho,
            "ratio_median": float(np.median(ratio)),
            "ratio_range": [float(ratio.min()), float(ratio.max())],
            "heat_ratio_median": float(np.median(heat[dt] / heat[ref])),
            "top8_kept": kept,
            "best_of_ref_rank": int(_ranks(scores[dt])[np.argmin(scores[ref])]),
        }
        print(
            f"{dt:>16} {rho:9.3f} {row['ratio_median']:13.3f} "
            f"[{ratio.min():6.3f}, {ratio.max():6.3f}] {row['heat_ratio_median']:11.3f} {kept:10d}"
        )
    record = {"machine": machine_info("optax"), "settings": vars(args), "names": list(names), "rows": rows}
    record["values"] = np.asarray(values).tolist()
    save_record(args.record, record)
    print(f"wrote {args.record}")
    del tuning
    return 0


if __name__ == "__main__":
    sys.exit(main())
