"""How the raced gradient tuner's pick depends on its random directions, for a few race designs.

    python experiments/tuner_seeds.py [--designs 2x24,3x20] [--seeds 0,10,20,30] [--replicas 32]

A design ``CxS`` races C chains over S steps (`tuning.raced`, a quarter of S per chain for C > 2,
a third for C = 2, as `afmjax tune` does), grad-q's vector from its default start, each seed's
chains on their own smoothing directions; every pick is judged on `afmjax tune`'s 32 judging runs
per surface, paired to ZN-PI. Prints one row per design and seed and records them with the
machine and versions in results/tuner_seeds.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

from machine import results_path

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

sys.path.insert(0, os.path.dirname(__file__))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--designs", default="2x24,3x20", help="comma separated CHAINSxSTEPS (default 2x24,3x20)")
    ap.add_argument("--seeds", default="0,10,20,30", help="race seeds (default 0,10,20,30)")
    ap.add_argument(
        "--fraction",
        type=float,
        default=None,
        help="race fraction for every design (default: 1/3 for 2 chains, 1/4 above)",
    )
    ap.add_argument("--replicas", type=int, default=32, help="judging replicas per surface (default 32)")
    ap.add_argument("--record", default=results_path("tuner_seeds.json"))
    args = ap.parse_args(argv)

    from machine import machine_info, save_record

    import afmjax as aj

    aj.devices.use_host_cores()
    import tuning
    from tuning.methods import DEFAULT_START, Q_START

    problem = tuning.make_problem(periods=600.0)
    exact = tuning.prepare(problem)
    select = tuning.replicate(exact, 8, offset=args.replicas)
    zn = tuning.compare(problem, methods=("zn",), replicas=args.replicas, progress=False)
    zn_runs = zn.extra["runs"]["zn"]
    start = dict(DEFAULT_START) | {"q_effective": Q_START}
    rows = []
    for design in args.designs.split(","):
        chains, steps = (int(v) for v in design.lower().split("x"))
        fraction = args.fraction or (1 / 3 if chains <= 2 else 1 / 4)
        for seed in (int(s) for s in args.seeds.split(",")):
            t0 = time.perf_counter()
            r = tuning.raced(
                None,
                select,
                start,
                starts=chains,
                steps=steps,
                seed=seed,
                race_fraction=fraction,
                learning_rate=1.0,
                gradient="smoothing",
                progress=False,
            )
            wall = time.perf_counter() - t0
            gains = dict(r.gains)
            q = gains.pop("q_effective")
            judge = tuning.replicate(tuning.prepare(dataclasses.replace(problem, q_effective=q)), args.replicas)
            runs = tuning.evaluate(judge, gains).runs[:, :, 0]
            pr = tuning.paired_ratio(runs, zn_runs)
            row = {
                "design": design,
                "seed": seed,
                "gains": r.gains,
                "selected": r.objective,
                "chains": list(r.chains),
                "evaluations": r.evaluations["exact"],
                "wall_s": wall,
                "ratio_to_zn": pr["robust"],
                "ratio_to_zn_ci95": list(pr["robust_ci"]),
            }
            rows.append(row)
            lo, hi = row["ratio_to_zn_ci95"]
            print(
                f"{design:6} seed {seed:3d}: x ZN {pr['robust']:.3g} [{lo:.3g}, {hi:.3g}], Q_eff {q:.3g}, "
                f"{row['evaluations']} evaluations, {wall:.0f} s, chains {[f'{c:.3g}' for c in r.chains]}",
                flush=True,
            )
    save_record(args.record, {"rows": rows, "replicas": args.replicas, "machine": machine_info("optax")})
    print(f"written: {args.record}")


if __name__ == "__main__":
    main()
