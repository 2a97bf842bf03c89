"""Benchmark: what a 64 x 64 image costs, lines in order against independent lines, and what it is made of.

Run: python experiments/bench_image.py [--lines 64] [--pixels 64] [--repeat 2]. Prints a table
and writes results/bench_image.json with the machine and versions. Side by side in one process:
one image of the 4 um grating at 1 mm/s (`tapping`, 8 ns steps, ZN-PI's gains of the default
problem, quiet), scanned

- in order (trace then retrace of every line, the loop's state carried: twice the scans), and
- with independent lines (every trace from the engaged state, all at once under vmap),

each as shipped (the lines' 1024-point height tables looked up by one multiply, they are evenly
spaced, `afmjax.surfaces.interp`; the records and their tone harmonics summed in the step loop,
``observe='image'``) and with one of the two undone: the binary search that a table of uneven
spacing takes, and ``observe='full'`` (every step's state emitted and the records' harmonics
and impacts recomputed from them, vectorised). Each case is compiled first (its compile count
and seconds by `afmjax.compiles`), then timed ``--repeat`` times with the cases interleaved,
the best kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

KP, KI = 10.4, 1.08e5  # ZN-PI on the default tuning problem (docs: the tuner comparison)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=64)
    ap.add_argument("--pixels", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=2, help="timed rounds, the best kept (default 2)")
    ap.add_argument("--out", default=None, help="the record's path (default results/bench_image.json)")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(__file__))
    from machine import machine_info, results_path, save_record

    import afmjax as aj
    from afmjax import imaging

    params = aj.replace(aj.get_preset("tapping").params, base=aj.get_preset("tapping").base_height)
    control, spec = aj.make_control("pi", kp=KP, ki=KI, setpoint=0.9)
    smp = imaging.sample("grating", 4e-6)
    opts = dict(dt=8e-9, scan_speed=1e-3, lines=args.lines, pixels=args.pixels, warm_periods=800)
    evenly, make_run = imaging.line_surfaces, imaging.make_run

    def by_search(*a, **k):  # the same tables, taken as unevenly spaced
        return dataclasses.replace(evenly(*a, **k), uniform=False, material_uniform=False)

    def observe_full(*a, **k):  # every state emitted, the records' harmonics recomputed
        return make_run(*a, **(k | {"observe": "full"}))

    variants = {
        "as shipped": {},
        "binary search": {"line_surfaces": by_search},
        "observe full": {"make_run": observe_full},
    }
    cases = [(order, variant) for order in ("sequential", "independent") for variant in variants]

    def image(order, variant):
        for name, fn in variants[variant].items():
            setattr(imaging, name, fn)
        try:
            return imaging.scan_image(params, smp, control, spec, **opts, order=order)
        finally:
            imaging.line_surfaces, imaging.make_run = evenly, make_run

    rows = []
    for order, variant in cases:
        with aj.compiles.counting() as c:
            t0 = time.perf_counter()
            im = image(order, variant)
            first = time.perf_counter() - t0
        rows.append(
            dict(
                order=order,
                variant=variant,
                first_s=first,
                compiles=c.compiles,
                compile_s=c.compile_s,
                wall_s=float("inf"),
                topography_rmse_nm=im.topography_rmse_nm,
            )
        )
        print(f"  compiled: {order}, {variant} ({first:.1f} s)", file=sys.stderr, flush=True)
    for _ in range(args.repeat):
        for row in rows:
            t0 = time.perf_counter()
            image(row["order"], row["variant"])
            row["wall_s"] = min(row["wall_s"], time.perf_counter() - t0)
    base = {r["variant"]: r["wall_s"] for r in rows if r["order"] == "independent"}
    for r in rows:
        r["x_independent"] = r["wall_s"] / base[r["variant"]]
    head = ("first [s]", "again [s]", "x indep.", "compiles", "RMSE nm")
    print(f"{'order':12} {'variant':14} " + " ".join(f"{h:>9}" for h in head))
    for r in rows:
        print(
            f"{r['order']:12} {r['variant']:14} {r['first_s']:9.2f} {r['wall_s']:9.2f} {r['x_independent']:9.2f} "
            f"{r['compiles']:9d} {r['topography_rmse_nm']:9.3f}"
        )
    path = args.out or results_path("bench_image.json")
    save_record(path, {"meta": machine_info(), "settings": vars(args) | {"kp": KP, "ki": KI}, "rows": rows})
    print(f"written: {path}")


if __name__ == "__main__":
    main()
