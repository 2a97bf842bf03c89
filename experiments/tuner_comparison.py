"""The gradient tuner against CMA-ES on the default tuning problem, judged on paired replicas.

    python experiments/tuner_comparison.py [--methods zn,grad-q,cma,cma-4x] [--replicas 32] [--out DIR]

Runs `tuning.compare` (what ``afmjax tune`` runs, one CPU device per core) with the methods
named, prints per method the tuned settings, the robust ratio to ZN-PI with its paired bootstrap
95 % interval, the same paired ratio to the best derivative-free method run (``cma-4x``, else
``cma``), the exact evaluations and trajectory-steps used, the wall time and the topography RMSE
(which the ISE does not see), what the sample feels, the same picks judged on held-out
conditions (`tuning.compare`'s: twice the scan speed, another square wave, fresh noise), then the same as a
markdown table; writes results/tuner_comparison.json with the machine and versions, which
``experiments/render_docs.py`` renders into the README and the docs.
CMA-ES gets grad-q's budget of exact evaluations (``cma``) and 4x it (``cma-4x``): run grad-q
before them. ``--out``: keep each finished method there (`tuning.compare`'s), so that a rerun
recomputes only what is missing.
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
    ap.add_argument(
        "--methods", default=None, help="default: tuning.LINE_METHODS over several lines, else zn,grad-q,cma,cma-4x"
    )
    ap.add_argument("--lines", type=int, default=4, help="scan lines per surface (default 4; 1: one line)")
    ap.add_argument("--replicas", type=int, default=32, help="judging replicas per surface (default 32)")
    ap.add_argument("--periods", type=float, default=600.0)
    ap.add_argument(
        "--envelope", default="auto", help="what tuners also select on, as afmjax tune --envelope (default auto)"
    )
    ap.add_argument(
        "--family", default="auto", help="the specimens the runs draw, as afmjax tune --family (default auto)"
    )
    ap.add_argument("--record", default=None, help="default results/tuner_comparison.json (lines_4 added over lines)")
    ap.add_argument("--out", default=None, help="folder keeping each finished method (resume)")
    args = ap.parse_args(argv)
    if args.record is None:
        name = "tuner_comparison.json" if args.lines == 1 else f"tuner_comparison_lines_{args.lines}.json"
        args.record = results_path(name)

    from machine import machine_info, save_record

    import afmjax as aj

    aj.devices.use_host_cores()  # as the `afmjax` console script: one CPU device per core
    import tuning

    default = ",".join(tuning.LINE_METHODS) if args.lines > 1 else "zn,grad-q,cma,cma-4x"
    methods = [m for m in (args.methods or default).split(",") if m]
    from tuning.cli.options import parse_envelope
    from tuning.family import parse_family

    envelope = parse_envelope(args.envelope, args.lines)
    family = parse_family(args.family, args.lines)
    problem = tuning.make_problem(periods=args.periods, lines=args.lines, envelope=envelope, family=family)
    t0 = time.perf_counter()
    comp = tuning.compare(problem, methods=methods, replicas=args.replicas, progress=True, out=args.out)
    wall = time.perf_counter() - t0
    runs = comp.extra.get("runs", {})
    ref = next((m for m in ("cma-4x", "cma") if m in runs), None)
    for r in comp.results:  # paired against the best derivative-free method, on the same judging runs
        if ref is not None and r["method"] != ref and np.shape(runs[r["method"]]) == np.shape(runs[ref]):
            pr = tuning.paired_ratio(runs[r["method"]], runs[ref])
            r[f"ratio_to_{ref}"], r[f"ratio_to_{ref}_ci95"] = pr["robust"], list(pr["robust_ci"])

    print(
        f"\n{'method':8} {'settings':58} {'x ZN [95 % CI]':>24} {'evals':>6} {'Gsteps':>7} {'wall s':>7} "
        f"{'topography RMSE nm (per surface)':>34}"
    )
    for r in comp.results:
        settings = ", ".join(f"{k} {v:.3g}" for k, v in r["gains"].items())
        ci = r.get("ratio_to_zn_ci95", (float("nan"), float("nan")))
        ratio = f"{r.get('ratio_to_zn', float('nan')):.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"
        topo = " / ".join(f"{v['topography_rmse_nm']:.2f}" for v in r["surfaces"].values())
        print(
            f"{r['method']:8} {settings:58} {ratio:>24} {r['evaluations']:6d} {r['trajectory_steps'] / 1e9:7.3g} "
            f"{r['wall_s']:7.1f} {topo:>34}"
        )
        if ref is not None and f"ratio_to_{ref}" in r:
            lo, hi = r[f"ratio_to_{ref}_ci95"]
            print(f"{'':8} x {ref} on the same runs: {r[f'ratio_to_{ref}']:.3g} [{lo:.3g}, {hi:.3g}]")
        if "ratio_to_zn" in r.get("held_out", {}):
            h = r["held_out"]
            lo, hi = h["ratio_to_zn_ci95"]
            topo = f", topography {h['topography_ratio_to_zn']:.3g} x ZN" if "topography_ratio_to_zn" in h else ""
            where = ", ".join(h["surfaces"])
            print(f"{'':8} held out ({where}): {h['ratio_to_zn']:.3g} [{lo:.3g}, {hi:.3g}] x ZN{topo}")
    print()
    print(markdown(comp.results, ref))
    record = {"machine": machine_info("optax", "cma"), "settings": vars(args), "wall_s": wall, "results": comp.results}
    record["budget_aJ_per_period"] = comp.extra["budget_aJ_per_period"]
    save_record(args.record, record)
    print(f"\nwritten: {args.record} ({wall:.0f} s)")
    return 0


def markdown(results, ref) -> str:
    """The comparison as a markdown table (README and docs): settings, ratio to ZN-PI and to
    ``ref`` with paired 95 % intervals."""

    def ci(r, key):
        if key not in r:
            return "-"
        lo, hi = r[f"{key}_ci95"]
        return f"{r[key]:.3g} [{lo:.3g}, {hi:.3g}]"

    ff = any("ff_gain" in r["gains"] for r in results)
    head = ["method", "Kp", "Ki [1/s]", "f_c [kHz]", "Q_eff"]
    head += ["feedforward L / lead [us] / filter [kHz]"] if ff else []
    head += ["robust ISE [nm^2 s]", "x ZN [95 % CI]"]
    head += [f"x {ref} [95 % CI]"] if ref else []
    head += ["x ZN-PI without Q-control / re-tuned at Q_eff", "x PI grid at Q_eff"]
    head += ["flat / ramp / square x ZN", "topography RMSE [nm]"]
    head += ["topography RMSE x ZN [95 % CI]"] if ff else []
    head += ["sample: aJ per period (largest surface)"]
    held = any("ratio_to_zn" in r.get("held_out", {}) for r in results)
    head += ["held out (2x speed, another square, fresh noise): x ZN [95 % CI]"] if held else []
    head += ["exact evaluations", "wall [s]"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        g = r["gains"]
        cells = [
            r["method"],
            f"{g['kp']:.3g}",
            f"{g['ki']:.3g}",
            f"{g.get('lockin_bandwidth', 20e3) / 1e3:.3g}",
            f"{g['q_effective']:.3g}" if "q_effective" in g else "off",
        ]
        if ff:
            on = g.get("ff_gain", 0.0) > 0
            text = f"{g['ff_gain']:.3g} / {g['ff_lead'] * 1e6:.3g} / {g['ff_bandwidth'] / 1e3:.3g}" if on else "off"
            cells.append(text)
        cells += [f"{r['objective']:.3g}", ci(r, "ratio_to_zn")]
        cells += [ci(r, f"ratio_to_{ref}")] if ref else []
        both = "-" if "ratio_to_zn_plain" not in r else f"{ci(r, 'ratio_to_zn_plain')} / {ci(r, 'ratio_to_zn_same_q')}"
        cells += [both, ci(r, "ratio_to_grid_same_q")]
        worst = max(v.get("dissipation_aJ_per_period", float("nan")) for v in r["surfaces"].values())
        over = "" if r.get("within_budget", True) else " (over budget)"
        cells += [
            " / ".join(f"{s.get('ratio_to_zn', float('nan')):.3g}" for s in r["surfaces"].values()),
            " / ".join(f"{s['topography_rmse_nm']:.2f}" for s in r["surfaces"].values()),
        ]
        cells += [ci(r, "topography_ratio_to_zn")] if ff else []
        cells += [f"{worst:.3g}{over}"]
        cells += [ci(r.get("held_out", {}), "ratio_to_zn")] if held else []
        cells += [str(r["evaluations"]), f"{r['wall_s']:.0f}"]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


if __name__ == "__main__":
    sys.exit(main())
