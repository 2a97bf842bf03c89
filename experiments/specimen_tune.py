"""Tuned on a measured specimen: held-out row blocks, and the default tune's loop on every image.

    python experiments/specimen_tune.py --files DIR --default-loop tuned/loop.toml
        [--tune sample_0.jpk-qi-image] [--speed-um-s 250] [--out results/specimen_tune.json]

``--files``: a folder of measured images (AFMReader's public example files, tests/resources of
https://github.com/AFM-SPM/AFMReader; not shipped here). ``--default-loop``: the loop file of
the default ``afmjax tune --out tuned`` (its pick on the calibration lines).

1. The problem of ``--tune`` (particles 30-45 nm high on 500 nm): its 16 lines at the scan
   speed in blocks of 4 scanned in order, the even blocks selected on, the odd ones held out
   (`tuning.specimen.sample_problem`), tuned by zn, zn-ff, the grid and grad-ff with the
   default loop judged beside them (``loop:``), every pick then judged on the held-out blocks
   with fresh noise streams: ISE and topography RMSE paired to ZN-PI with 95 % intervals, the
   tip's time off the sample, the sample's dissipation.
2. Every other image of the folder: ZN-PI and the default loop judged on its blocks (the
   selected and the held-out half, two independent sets of noise streams).

Writes the record (machine and versions), rendered into the docs by experiments/render_docs.py.
About 15 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

from machine import machine_info, results_path, save_record  # noqa: E402

import afmjax  # noqa: E402

afmjax.configure_xla()

KEYS = ("ratio_to_zn", "topography_ratio_to_zn")


def _summary(entry: dict) -> dict:
    """What the record keeps of a method's entry: gains, paired ratios on the problem and held out."""
    out = {"method": entry["method"], "gains": entry["gains"], "wall_s": entry["wall_s"]}
    for where, e in (("problem", entry), ("held_out", entry.get("held_out"))):
        if not e:
            continue
        row = {k: e[k] for k in KEYS if k in e} | {k + "_ci95": e[k + "_ci95"] for k in KEYS if k in e}
        if where == "problem":
            s = e["surfaces"].values()
            row["topography_rmse_nm"] = [v["topography_rmse_nm"] for v in s]
            row["probe_loss_fraction"] = [v["probe_loss_fraction"] for v in s]
            row["dissipation_aJ_per_period"] = [v["dissipation_aJ_per_period"] for v in s]
        else:
            row["topography_rmse_nm"] = e["surfaces_topography_rmse_nm"]
            row["probe_loss_fraction"] = e["surfaces_probe_loss_fraction"]
            row["dissipation_aJ_per_period"] = e["surfaces_dissipation_aJ_per_period"]
        out[where] = row
    return out


def _line(name, r):
    h = r.get("held_out", {})
    p = r["problem"]
    fmt = lambda d, k: f"{d[k]:.3g} [{d[k + '_ci95'][0]:.3g}, {d[k + '_ci95'][1]:.3g}]" if k in d else "-"  # noqa: E731
    loss = max(h.get("probe_loss_fraction", p["probe_loss_fraction"]))
    print(
        f"{name:22} {r['method']:14} ISE {fmt(p, 'ratio_to_zn'):24} topo {fmt(p, 'topography_ratio_to_zn'):24} "
        f"held out ISE {fmt(h, 'ratio_to_zn'):24} topo {fmt(h, 'topography_ratio_to_zn'):24} "
        f"off {100 * loss:.2g} %",
        flush=True,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", required=True, help="a folder of measured images")
    ap.add_argument("--default-loop", required=True, help="the default tune's loop file")
    ap.add_argument("--tune", default="sample_0.jpk-qi-image", help="the image tuned on (in --files)")
    ap.add_argument("--speed-um-s", type=float, default=250.0, help="scan speed [um/s] (default 250)")
    ap.add_argument("--methods", default="zn,zn-ff,grid,grad-ff", help="the tuners on --tune")
    ap.add_argument("--objective", default="topography", help="the tuners' objective (default topography)")
    ap.add_argument(
        "--part",
        default="all",
        help="all, tuned or others: run that part and keep the other from the record --out holds",
    )
    ap.add_argument("--out", default=results_path("specimen_tune.json"))
    args = ap.parse_args(argv)

    import afmjax as aj
    import tuning
    from afmjax.specimen import FORMATS, file_format
    from tuning.problem import ENVELOPE
    from tuning.specimen import sample_problem

    def read(name):
        with contextlib.redirect_stderr(io.StringIO()):
            return aj.read_sample(os.path.join(args.files, name))

    loop = f"loop:{args.default_loop}"
    opts = dict(replicas=32, progress=False)
    record = {}
    if args.part != "all" and os.path.exists(args.out):
        with open(args.out) as fh:
            record = json.load(fh)
    record |= dict(speed_um_s=args.speed_um_s, default_loop=args.default_loop, machine=machine_info("optax"))
    t0 = time.perf_counter()
    if args.part in ("all", "tuned"):
        smp = read(args.tune)
        kw = dict(scan_speed=args.speed_um_s * 1e-6, objective=args.objective)
        problem = sample_problem([smp], envelope=ENVELOPE, **kw)
        comp = tuning.compare(problem, methods=[*args.methods.split(","), loop], **opts)
        record["tuned"] = dict(
            file=args.tune,
            description=smp.description,
            objective=args.objective,
            problem=tuning.problem_dict(problem)["specimen"],
            wall_s=time.perf_counter() - t0,
            results=[_summary(e) for e in comp.results],
        )
        for r in record["tuned"]["results"]:
            _line(args.tune, r)
        save_record(args.out, record)
    if args.part == "tuned":
        return
    record["others"] = []
    for name in sorted(os.listdir(args.files)):
        if name == args.tune or file_format(name) not in FORMATS:
            continue
        smp = read(name)
        problem = sample_problem([smp], scan_speed=args.speed_um_s * 1e-6, envelope=None)
        t1 = time.perf_counter()
        comp = tuning.compare(problem, methods=["zn", loop], **opts)
        entry = dict(file=name, description=smp.description, wall_s=time.perf_counter() - t1)
        entry["results"] = [_summary(e) for e in comp.results]
        record["others"].append(entry)
        for r in entry["results"]:
            _line(name, r)
        save_record(args.out, record)
    record["wall_s"] = time.perf_counter() - t0
    save_record(args.out, record)
    print(f"written: {args.out} ({record['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
