"""Topography error of a raster image against scan speed (issue: closed loop, images).

Scans the shipped grating (0.25 um, 5 nm lines) on `tapping` with the lock-in PI loop at a range
of speeds, prints a table and writes results/image_speed.json (with the machine and versions)
and results/image_speed.png. About two minutes on 2 cores.

    python experiments/image_speed.py [--speeds 5,10,20,40,80] [--out results]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import afmjax
import afmjax as aj
from afmjax.imaging import sample, scan_image
from afmjax.loop import make_control

afmjax.configure_xla()  # its XLA options, before the first JAX computation


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", default="5,10,20,40,80", help="scan speeds [um/s], comma separated")
    ap.add_argument("--ki", type=float, default=5e3, help="integral gain [1/s]")
    ap.add_argument("--out", default="results", help="output folder")
    args = ap.parse_args(argv)
    speeds = [float(v) for v in args.speeds.split(",")]
    os.makedirs(args.out, exist_ok=True)
    p = aj.get_preset("tapping").params
    control, spec = make_control("pi", ki=args.ki, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3)
    smp = sample("grating", 0.25e-6)
    rows = []
    print(f"{'speed um/s':>10} {'RMSE nm':>8} {'offset nm':>9} {'|e| nm':>7} {'loss':>5} {'wall s':>7}")
    for v in speeds:
        t0 = time.perf_counter()
        im = scan_image(
            p,
            smp,
            control,
            spec,
            dt=8e-9,
            scan_speed=v * 1e-6,
            lines=2,
            pixels=16,
            warm_periods=800,
            order="independent",
        )
        row = dict(
            speed_um_s=v,
            topography_rmse_nm=im.topography_rmse_nm,
            offset_nm=im.offset_nm,
            amplitude_error_mean_abs_nm=float(np.abs(im.error).mean()),
            probe_loss_fraction=im.probe_loss_fraction,
            wall_s=time.perf_counter() - t0,
        )
        rows.append(row)
        print(
            f"{v:10.3g} {row['topography_rmse_nm']:8.3f} {row['offset_nm']:9.3f} "
            f"{row['amplitude_error_mean_abs_nm']:7.3f} {row['probe_loss_fraction']:5.2f} {row['wall_s']:7.1f}"
        )
    from machine import machine_info

    meta = machine_info() | dict(
        problem="tapping, grating 0.25 um (5 nm lines, period 62.5 nm), 2 x 16 pixels, lock-in PI",
        ki_per_s=args.ki,
    )
    with open(os.path.join(args.out, "image_speed.json"), "w") as fh:
        json.dump(dict(meta=meta, rows=rows), fh, indent=2)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6), constrained_layout=True)
    ax.loglog(speeds, [r["topography_rmse_nm"] for r in rows], "o-")
    ax.set_xlabel("scan speed [um/s]")
    ax.set_ylabel("topography RMSE [nm]")
    ax.set_title(f"grating on tapping, PI Ki = {args.ki:g} /s")
    ax.grid(True, which="both", alpha=0.3)
    fig.savefig(os.path.join(args.out, "image_speed.png"), dpi=110)
    print(f"written: {args.out}/image_speed.json, {args.out}/image_speed.png")


if __name__ == "__main__":
    main()
