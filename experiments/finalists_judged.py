"""Every finalist of the seeds' final picks judged: how much a better final selection could give.

    python experiments/finalists_judged.py [--records results/tune_seeds_base.json,results/tune_seeds_stall.json]

Reads records of `experiments/tune_seeds.py` (a later record's seed replaces an earlier one's) and
judges every finalist each seed's final pick chose among (`tuning.finalist.final_pick`; ZN-PI, the
incumbent, left out) as the tune judges its picks: ZN-PI's loop and the default problem's judging
runs (32 a surface, paired), held out on twice the speed and another square. Per seed it prints
each finalist's selecting and fresh scores beside its judged ratios, then the picks against the
best judged finalist of each seed (an oracle no tuner has: it reads the judging runs), with the
spread over seeds of both; writes results/finalists_judged.json with the machine and versions.
What it tells: where the oracle's spread is as wide as the picks', no rule for choosing among
these finalists narrows it; only other finalists (another search) can. Run it alone: ~4 min.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(__file__))
from machine import machine_info, results_path, save_record  # noqa: E402

import afmjax  # noqa: E402

afmjax.configure_xla()  # its XLA options, before the first JAX computation


def spread(values) -> dict:
    """The median of ``values`` and their largest distance below and above it, as fractions."""
    m = statistics.median(values)
    return {"median": m, "below": min(values) / m - 1.0, "above": max(values) / m - 1.0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--records",
        default=f"{results_path('tune_seeds_base.json')},{results_path('tune_seeds_stall.json')}",
        help="tune_seeds records, comma separated; a later one's seed replaces an earlier one's",
    )
    ap.add_argument("--record", default=results_path("finalists_judged.json"))
    args = ap.parse_args(argv)
    seeds = {}
    for path in args.records.split(","):
        with open(path) as fh:
            for row in json.load(fh)["rows"]:
                seeds[row["seed"]] = row | {"from": os.path.basename(path)}

    afmjax.devices.use_host_cores()
    from tune_seeds import _judged

    import tuning
    from tuning.cli import build_parser, options
    from tuning.problem import DETECTOR_NOISE, held_out_problem, prepare, replicate

    problem = options.problem_from_flags(build_parser().parse_args(["tune"]))  # the default tune's
    comp = tuning.compare(problem, methods=("zn",), progress=False)
    zn_runs = comp.extra["runs"]["zn"]
    noise = dict(noise="instrument", temperature=300.0, detector_noise=DETECTOR_NOISE)
    held = replicate(prepare(held_out_problem(problem)), 32, **noise, seed=1)
    zn_held = tuning.evaluate(held, comp.results[0]["gains"]).runs[:, :, 0]
    rows = []
    for seed, row in sorted(seeds.items()):
        final = row["final"]
        for i, f in enumerate(final["finalists"]):
            if f["selecting"] is None:  # the incumbent, ZN-PI's loop
                continue
            judged = _judged(zn_runs, tuning.evaluate(comp.judge, f["gains"]).runs[:, :, 0])
            out = _judged(zn_held, tuning.evaluate(held, f["gains"]).runs[:, :, 0])
            rows.append(
                {
                    "seed": seed,
                    "finalist": i,
                    "picked": i == final["picked"],
                    "selecting": f["selecting"],
                    "fresh": f["fresh"],
                    "ratio": judged["ratio"],
                    "ci95": judged["ci95"],
                    "held_out": out["ratio"],
                    "held_out_ci95": out["ci95"],
                    "gains": f["gains"],
                    "record": row["from"],
                }
            )
            r = rows[-1]
            print(
                f"seed {seed} finalist {i}{' (picked)' if r['picked'] else ''}: selecting {r['selecting']:.3f} "
                f"fresh {r['fresh']:.3f} -> {r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] x ZN-PI, "
                f"held out {r['held_out']:.3f}",
                flush=True,
            )
    by_seed = {s: [r for r in rows if r["seed"] == s] for s in seeds}
    picks = [next(r for r in rs if r["picked"]) for rs in by_seed.values()]
    best = [min(rs, key=lambda r: r["ratio"]) for rs in by_seed.values()]
    # the picks judged here against the record's own judging of them: the same runs, the same digits
    reproduced = all(
        abs(p["ratio"] - seeds[p["seed"]]["final"]["ratio"]) < 1e-9
        and abs(p["held_out"] - seeds[p["seed"]]["final"]["held_out"]) < 1e-9
        for p in picks
    )
    summary = {
        "reproduced": reproduced,
        "picks": spread([r["ratio"] for r in picks]),
        "picks_held_out_worst": max(r["held_out"] for r in picks),
        "oracle": spread([r["ratio"] for r in best]),
        "oracle_held_out_worst": max(r["held_out"] for r in best),
        "pick_is_best": sum(p is b for p, b in zip(picks, best, strict=True)),
    }
    for label in ("picks", "oracle"):
        s = summary[label]
        print(
            f"{label}: median {s['median']:.3f}, spread {100 * s['below']:+.0f} % / {100 * s['above']:+.0f} %, "
            f"held out worst {summary[label + '_held_out_worst']:.3f}"
        )
    print(f"the picks' judged ratios as their records have them: {reproduced}")
    record = {"machine": machine_info("optax"), "settings": vars(args), "rows": rows, "summary": summary}
    save_record(args.record, record)
    print(f"written: {args.record}")


if __name__ == "__main__":
    main()
