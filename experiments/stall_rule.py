"""What stopping a stalled chain would have saved, and cost, on the search paths of a seeds record.

    python experiments/stall_rule.py [--record results/tune_seeds.json] [--stall 2,3,4,5]

Reads a record of `experiments/tune_seeds.py` (each seed's search path: every iteration's exact
value on the selecting runs, the finalists and the work) made with no stopping rule, and for each
``--stall`` S replays the rule `tuning.autotune` applies with ``stall=S``: a chain ends after S
iterations in a row without a new best. The replay is exact, not a model: the smoothing chain's
iterations are a deterministic function of the same runs, so a chain stopped at iteration k has
run exactly the first k iterations of the unstopped one, and the final pick (`tuning.finalist`)
chooses among the finalists of what remains. A seed's pick is unchanged where none of its
finalists came from the iterations the rule removes: then its judged ratios are those of the
record, digit for digit. Where a removed point was a finalist the pick may move, and only a run
says where (the table says so). The race (a third of the steps, two chains) is replayed only
for S at least its length minus one, where it cannot stop before its end (the record keeps the
race's winner alone). Prints a table per S and writes results/stall_rule.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from machine import machine_info, results_path, save_record  # noqa: E402


def stopped_at(values, stall: int) -> int:
    """How many of the iterations ``values`` (each its exact value, None where not finite) a
    chain with ``stall`` runs: it ends after ``stall`` in a row without a new best."""
    best, run = float("inf"), 0
    for i, v in enumerate(values):
        if v is not None and v < best:
            best, run = v, 0
        else:
            run += 1
        if run >= stall:
            return i + 1
    return len(values)


def replay(row: dict, stall: int, one: int) -> dict:
    """One seed of a tune_seeds record under ``stall``: iterations run and saved, work saved,
    and whether any finalist came from an iteration the rule removes; ``one``: an iteration's
    trajectory-steps."""
    history = row["path"]["history"]
    race = [h for h in history if h["chain"] != "continued"]
    rest = [h for h in history if h["chain"] == "continued"]
    if stall < len(race) - 1:
        raise SystemExit(f"stall {stall}: the race of {len(race)} iterations could stop early; not replayed")
    ran = stopped_at([h["exact_objective"] for h in rest], stall)
    removed = {h["exact_objective"] for h in rest[ran:]} - {h["exact_objective"] for h in history[: len(race) + ran]}
    finalists = row["final"]["finalists"]
    moved = [f for f in finalists if f["selecting"] in removed]
    steps = row["path"]["trajectory_steps"]
    return {
        "seed": row["seed"],
        "continued": [ran, len(rest)],
        "saved_iterations": len(rest) - ran,
        "saved_trajectory_steps": (len(rest) - ran) * one,
        "saved_fraction": (len(rest) - ran) * one / steps,
        "pick_unchanged": not moved,
        "finalists_removed": len(moved),
        "ratio": row["final"]["ratio"],
        "held_out": row["final"]["held_out"],
        "best_at": min(range(len(history)), key=lambda i: history[i]["exact_objective"] or float("inf")),
    }


def iteration_steps(args: str) -> int:
    """Trajectory-steps of one chain's iteration on the problem of ``afmjax tune`` ``args``: 2 K + 1
    evaluations (K its --directions) of its selecting runs, the envelope's corner included."""
    import shlex

    import afmjax as aj

    aj.configure_xla()
    from tuning.cli import build_parser
    from tuning.cli.options import problem_from_flags
    from tuning.methods import search_defaults
    from tuning.problem import evaluation_steps, prepare

    flags = build_parser().parse_args(["tune", *shlex.split(args)])
    problem = problem_from_flags(flags)
    directions = flags.directions or search_defaults(problem)["directions"]
    return (2 * directions + 1) * evaluation_steps(prepare(problem), flags.select_replicas)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", default=results_path("tune_seeds.json"), help="a tune_seeds record without --stall")
    ap.add_argument("--stall", default="3,4,5", help="comma separated (default 3,4,5)")
    ap.add_argument("--out", default=results_path("stall_rule.json"))
    args = ap.parse_args(argv)
    with open(args.record) as fh:
        record = json.load(fh)
    one = iteration_steps(record["settings"].get("args", ""))
    rows = []
    for s in (int(v) for v in args.stall.split(",")):
        print(f"stall {s}:")
        for row in record["rows"]:
            r = replay(row, s, one) | {"stall": s}
            rows.append(r)
            print(
                f"  seed {r['seed']}: continued {r['continued'][0]} of {r['continued'][1]}, "
                f"saved {r['saved_fraction']:.0%} of grad-ff's work; "
                f"pick {'unchanged' if r['pick_unchanged'] else 'may move'} "
                f"({r['ratio']:.3f} x ZN-PI, held out {r['held_out']:.3f})"
            )
    save_record(args.out, {"meta": machine_info(), "settings": vars(args), "rows": rows})
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
