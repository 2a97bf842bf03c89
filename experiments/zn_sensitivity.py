"""How much the automated Ziegler-Nichols reference depends on the state it starts from.

    python experiments/zn_sensitivity.py [--offsets 8] [--replicas 32]

`tuning.zn` bisects the P-only loop's gain for a sustained oscillation on one step experiment
from the engaged state. This runs that search from the engaged state moved by k x 1e-3 nm
(`tuning.problem.REPLICA_DZ_NM`, the replicas' own offsets), k = 0 .. offsets - 1, and judges
each resulting ZN-PI on `afmjax tune`'s default problem (600 periods), 32 judging runs per surface, paired to k = 0 (the
reference every tuner is compared with). Prints a table; records it with the machine and
versions in results/zn_sensitivity.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from machine import results_path

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

sys.path.insert(0, os.path.dirname(__file__))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--offsets", type=int, default=8, help="starting states k = 0 .. offsets - 1 (default 8)")
    ap.add_argument("--replicas", type=int, default=32, help="judging replicas per surface (default 32)")
    ap.add_argument("--periods", type=float, default=600.0, help="tracking run length (default 600, as afmjax tune)")
    ap.add_argument("--record", default=results_path("zn_sensitivity.json"))
    args = ap.parse_args(argv)

    from machine import machine_info, save_record

    import afmjax as aj

    aj.devices.use_host_cores()
    import tuning
    from tuning.problem import REPLICA_DZ_NM

    problem = tuning.make_problem(periods=args.periods)  # `afmjax tune`'s default problem
    prep = tuning.prepare(problem)
    judge = tuning.replicate(prep, args.replicas)
    rows, runs = [], {}
    t0 = time.perf_counter()
    bar = aj.progress.bar(args.offsets, desc="ZN searches", unit="start")
    for k in range(args.offsets):
        moved = prep._replace(initial=prep.initial.at[:, 0].add(k * REPLICA_DZ_NM))
        row = {"offset_nm": k * REPLICA_DZ_NM}
        try:
            found = tuning.baselines.zn(moved)
        except aj.ParameterError as exc:  # the search found no bracket: no ZN gains from this start
            rows.append(row | {"error": str(exc)})
            bar.update(1)
            continue
        gains = {n: float(v) for n, v in found["gains"].items()}
        runs[k] = tuning.evaluate(judge, gains).runs[:, :, 0]
        rows.append(row | {"ku": float(found["ku"]), "tu_s": float(found["tu_s"]), "gains": gains})
        bar.update(1)  # after the start's work, so that the bar counts finished starts
    bar.close()
    for k, row in enumerate(rows):
        if k in runs and 0 in runs:
            pr = tuning.paired_ratio(runs[k], runs[0])
            row |= {
                "objective": float(runs[k].mean()),
                "ratio_to_reference": pr["robust"],
                "ratio_to_reference_ci95": list(pr["robust_ci"]),
                "surfaces_ratio": list(pr["surfaces"]),
            }
    print("| offset [nm] | Ku | Tu [us] | Kp | Ki [1/s] | robust ISE [nm^2 s] | x reference ZN [95 % CI] |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        if "error" in row:
            print(f"| {row['offset_nm']:.0e} | no bracket | - | - | - | - | - |")
            continue
        lo, hi = row.get("ratio_to_reference_ci95", (np.nan, np.nan))
        print(
            f"| {row['offset_nm']:.0e} | {row['ku']:.1f} | {row['tu_s'] * 1e6:.0f} | {row['gains']['kp']:.3g} | "
            f"{row['gains']['ki']:.3g} | {row.get('objective', np.nan):.3g} | "
            f"{row.get('ratio_to_reference', np.nan):.3g} [{lo:.3g}, {hi:.3g}] |"
        )
    save_record(
        args.record,
        {"rows": rows, "replicas": args.replicas, "wall_s": time.perf_counter() - t0, "machine": machine_info()},
    )
    print(f"written: {args.record}")


if __name__ == "__main__":
    main()
