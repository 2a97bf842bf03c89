"""The gradient tuner against CMA-ES on the default tuning problem, judged on paired replicas.

    python experiments/tuner_comparison.py [--methods zn,grad-q,cma,cma-4x] [--replicas 32]

Runs `tuning.compare` (what ``afmjax tune`` runs) with the methods named, prints per method the
tuned settings, the robust ratio to ZN-PI with its paired bootstrap 95 % interval, the exact
evaluations and trajectory-steps used, the wall time and the topography RMSE (which the ISE, read
from the loop's own estimate, does not see); writes results/tuner_comparison.json with the
machine and versions. CMA-ES gets grad-q's budget of exact evaluations (``cma``) and 4x it
(``cma-4x``): run grad-q before them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="zn,grad-q,cma,cma-4x")
    ap.add_argument("--replicas", type=int, default=32, help="judging replicas per surface (default 32)")
    ap.add_argument("--periods", type=float, default=600.0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "tuner_comparison.json"))
    args = ap.parse_args(argv)

    from machine import machine_info, save_record

    import tuning

    methods = [m for m in args.methods.split(",") if m]
    problem = tuning.make_problem(periods=args.periods)
    t0 = time.perf_counter()
    comp = tuning.compare(problem, methods=methods, replicas=args.replicas, progress=True)
    wall = time.perf_counter() - t0
    print(f"\n{'method':8} {'settings':58} {'x ZN [95 % CI]':>24} {'evals':>6} {'Gsteps':>7} {'wall s':>7} "
          f"{'topography RMSE nm (per surface)':>34}")  # fmt: skip
    for r in comp.results:
        settings = ", ".join(f"{k} {v:.3g}" for k, v in r["gains"].items())
        ci = r.get("ratio_to_zn_ci95", (float("nan"), float("nan")))
        ratio = f"{r.get('ratio_to_zn', float('nan')):.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"
        topo = " / ".join(f"{v['topography_rmse_nm']:.2f}" for v in r["surfaces"].values())
        print(f"{r['method']:8} {settings:58} {ratio:>24} {r['evaluations']:6d} {r['trajectory_steps'] / 1e9:7.3g} "
              f"{r['wall_s']:7.1f} {topo:>34}")  # fmt: skip
    record = {"machine": machine_info("optax", "cma"), "settings": vars(args), "wall_s": wall, "results": comp.results}
    save_record(args.out, record)
    print(f"\nwritten: {args.out} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
