"""Probe-loss recovery on measured and synthetic images: the default tune's loop with and without it, beside ZN-PI.

Run: python experiments/recovery_images.py --files DIR --loops DIR [--seeds 4] [--out ...]. ``--files``:
a folder of instrument files (AFMReader's tests/resources: https://github.com/AFM-SPM/AFMReader; not
part of its package, so not part of this repository); ``--loops``: a tune's loop files (``afmjax
tune --out DIR`` writes DIR/loops/zn.toml and grad-ff.toml). Every image in the folder that
afmjax reads, and the grating, the spheres and the mixed sample, imaged as `afmjax image` does (16 lines in order,
48 pixels, 250 um/s, the images' own sizes, 0.5 um for the synthetic ones) with the instrument's
noise (300 K, 100 fm/sqrt(Hz)), image k of every loop on key k (common random numbers): ZN-PI,
the default tune's grad-ff, and the same with `afmjax.recovery` (``--recover auto``: Ki raised
while the tip is lost, for the image's own falling slope). Per image: the mean topography RMSE,
its paired ratio to ZN-PI's with a 95 % bootstrap interval over the keys, the time with the tip
off the sample, what the sample takes (aJ per drive period, impulse per impact) and the lost
set's Ki. Writes results/recovery_images.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import afmjax

afmjax.configure_xla()
afmjax.devices.use_host_cores()

HERE = os.path.dirname(os.path.abspath(__file__))
SYNTHETIC = ("grating", "spheres", "mixed")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", required=True, help="a folder of instrument files (AFMReader's tests/resources)")
    ap.add_argument("--loops", required=True, help="a tune's loops folder (zn.toml, grad-ff.toml)")
    ap.add_argument("--seeds", type=int, default=4, help="noisy images per loop and sample (default 4)")
    ap.add_argument("--lines", type=int, default=16)
    ap.add_argument("--pixels", type=int, default=48)
    ap.add_argument("--speed-um-s", type=float, default=250.0)
    ap.add_argument("--size-um", type=float, default=0.5, help="the synthetic samples' size (default 0.5)")
    ap.add_argument("--out", default=None, help="the record (default results/recovery_images.json)")
    args = ap.parse_args(argv)
    sys.path.insert(0, HERE)
    import jax
    from machine import machine_info, results_path, save_record

    import afmjax as aj
    from afmjax.imaging import sample, scan_image
    from afmjax.loopfile import loop_instrument, read_loop
    from afmjax.recovery import falling_slope, recovery_ki, with_recovery
    from afmjax.specimen import FORMATS, file_format
    from tuning.problem import DETECTOR_NOISE, REPLICA_TEMPERATURE
    from tuning.stats import paired_ratio

    tapping = aj.get_preset("tapping")
    base = aj.replace(tapping.params, base=tapping.base_height)
    loops = {}
    for name in ("zn", "grad-ff"):
        params, control, spec = loop_instrument(read_loop(os.path.join(args.loops, f"{name}.toml")), base)
        loops[name] = (control, spec)
    noisy = aj.replace(params, temperature=REPLICA_TEMPERATURE, detector_noise=DETECTOR_NOISE)
    speed = args.speed_um_s * 1e-6
    opts = dict(dt=8e-9, scan_speed=speed, lines=args.lines, pixels=args.pixels, warm_periods=800)
    files = sorted(n for n in os.listdir(args.files) if file_format(n) in FORMATS)
    samples = [(n, lambda n=n: aj.read_sample(os.path.join(args.files, n))) for n in files]
    samples += [(n, lambda n=n: sample(n, args.size_um * 1e-6)) for n in SYNTHETIC]
    rows = []
    for name, make in samples:
        try:
            smp = make()
        except aj.ParameterError as e:
            print(f"  skipped {name}: {e}", file=sys.stderr)
            continue
        slope = falling_slope(smp, args.lines)
        control, spec = loops["grad-ff"]
        variants = dict(loops)
        variants["grad-ff + recovery"] = with_recovery(
            control, spec, recovery_ki(noisy, control, speed=speed, slope=slope)
        )
        per = {}
        t0 = time.perf_counter()
        for label, (c, s) in variants.items():
            ims = [scan_image(noisy, smp, c, s, **opts, key=jax.random.key(k)) for k in range(args.seeds)]
            per[label] = dict(
                rmse=[im.topography_rmse_nm for im in ims],
                loss=[im.probe_loss_fraction for im in ims],
                aj=[im.sample_aj_per_period for im in ims],
                impulse=[im.impulse_fn_s for im in ims],
            )
        zn = np.asarray([per["zn"]["rmse"]])
        for label, p in per.items():
            ratio = paired_ratio(np.asarray([p["rmse"]]), zn)
            row = dict(
                sample=name,
                size_um=smp.size * 1e6,
                falling_slope=slope,
                loop=label,
                ki_lost_per_s=float(variants[label][0].ki2) if variants[label][1].form == "hybrid" else None,
                topography_rmse_nm=float(np.mean(p["rmse"])),
                x_zn=float(ratio["robust"]),
                x_zn_ci95=[float(v) for v in ratio["robust_ci"]],
                probe_loss_fraction=float(np.mean(p["loss"])),
                sample_aj_per_period=float(np.mean(p["aj"])),
                impulse_fn_s=float(np.mean(p["impulse"])),
                per_image_rmse_nm=p["rmse"],
                per_image_probe_loss=p["loss"],
            )
            rows.append(row)
            lo, hi = row["x_zn_ci95"]
            print(
                f"{name:24} {label:20} {row['topography_rmse_nm']:8.3f} nm  x ZN {row['x_zn']:.3f} "
                f"[{lo:.3f}, {hi:.3f}]  tip off {row['probe_loss_fraction']:7.2%}  "
                f"{row['sample_aj_per_period']:.3g} aJ/period {row['impulse_fn_s']:.3g} fN s",
                flush=True,
            )
        print(f"  {name}: slope {slope:.3g}, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    out = args.out or results_path("recovery_images.json")
    save_record(out, {"machine": machine_info(), "settings": vars(args), "rows": rows})
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
