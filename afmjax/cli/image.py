"""``afmjax image``: a raster image of a 2-D sample, every line a closed-loop scan (in order by default).

A thin layer over `afmjax.imaging.scan_image`.
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np

from ..errors import ParameterError
from ..presets import get_preset
from ..run import MODES
from . import common
from .app import Command


def add_arguments(p):
    """The flags of ``afmjax image``."""
    common.add_instrument_flags(p)
    common.add_noise_flags(p)  # the instrument's noise, as the tuner judges with (off by default)
    p.add_argument(
        "--sample",
        default="grating",
        help="steps, pits, grating, rotated (the grating turned 3 deg), spheres, material or mixed (a flat, then 2 nm "
        "terraces, then 20-30 nm particles along y) (default grating); or a "
        "measured image: an instrument's file (.spm, .jpk, .jpk-qi-image, .h5-jpk, .ibw, .gwy, .stp, .top, "
        ".topostats; needs pip install 'afmjax[files]') or heights in nm (.npy, .npz, .csv, with --pixel-nm)",
    )
    common.add_measured_flags(p)
    # the defaults finish in under a minute on 2 cores; an instrument's 1 um at 10 um/s is ~100x that
    p.add_argument(
        "--size-um",
        type=float,
        help="side of the square sample [um] (default 0.25; a measured image: its own width, this rescales it)",
    )
    p.add_argument("--lines", type=int, default=4, help="scan lines (default 4)")
    p.add_argument(
        "--order",
        default="sequential",
        help="sequential (default: trace then retrace, line after line, the loop's state carried on, feedforward "
        "learned where the loop has it) or independent (every line from the engaged state, all at once: faster)",
    )
    p.add_argument("--pixels", type=int, default=16, help="pixels per line (default 16)")
    p.add_argument("--scan-speed-um-s", type=float, default=25.0, help="tip speed along a line [um/s] (default 25)")
    p.add_argument("--dt-ns", type=float, default=8.0, help="time step [ns] (default 8, as the tuning runs)")
    p.add_argument(
        "--base-nm", type=float, help="base height [nm] above the surface where engaging starts (default: the preset's)"
    )
    p.add_argument("--warm-periods", type=float, default=800.0, help="engaging run over a flat [periods]")
    p.add_argument("--lead-periods", type=float, default=100.0, help="settling before each line [periods]")
    p.add_argument("--mode", default="exact", help="exact (impact reset) or smooth (penalty contact)")
    p.add_argument(
        "--compare",
        metavar="A.toml,B.toml",
        help="image the same sample with each loop file (afmjax tune --out writes them) and show their images and "
        "error maps side by side (--plot); replaces --loop and the loop flags",
    )
    p.add_argument(
        "--recover",
        default="off",
        help="probe-loss recovery: while the tip is off the sample the loop's Ki is raised so that the base comes "
        "down as fast as the sample falls away (afmjax.recovery): auto (the sample's own steepest slopes along "
        "the scanned lines), a falling slope (height per length, e.g. 0.5) or off (default)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="noisy images of each loop, on seeds --seed, --seed + 1, ... all at once (needs the instrument's "
        "noise); the numbers are their means, each image's in per_seed; the plot and --npz show the first "
        "(default 1)",
    )
    p.add_argument("--plot", metavar="FILE", help="save the images (PNG)")
    p.add_argument("--npz", metavar="FILE", help="save the image arrays (NumPy .npz)")
    p.add_argument("--json", action="store_true", help="print one JSON object, images included")
    common.long_flags(p)
    common.add_loop_flags(p.add_argument_group("feedback loop (default: lock-in PI, Kp = 3, Ki = 6.6e4 /s)"))
    p.set_defaults(controller="pi", kp=3.0, ki=6.6e4)


def run(args) -> int:
    """Run ``afmjax image`` on the parsed flags ``args``; returns the exit status."""
    import time

    from ..estimate import check, estimate
    from ..imaging import image_runs
    from ..params import replace
    from ..progress import bar

    if args.loop or args.compare:
        common.adopt_loop_preset(args, [args.loop] if args.loop else [f for f in args.compare.split(",") if f])
    preset = get_preset(args.preset)
    mode = common.choice("--mode", args.mode, MODES)
    if args.controller == "off" and not (args.loop or args.compare):
        raise ParameterError("--controller", "off", "a controller: an image needs the feedback loop")
    smp = _sample(args)
    common.check_plot_path(args.plot)
    common.check_plot_path(args.npz)
    common.refuse_set_base(args.set)
    height = preset.base_height if args.base_nm is None else args.base_nm * 1e-9
    if not (math.isfinite(height) and height > 0):
        raise ParameterError("--base-nm", args.base_nm, "a height > 0 nm above the surface where engaging starts")
    params = replace(
        common.instrument_params(args, preset, common.noise_overrides(args)), base=height
    )  # over a flat at 0
    dt = common.positive("--dt-ns", args.dt_ns) * 1e-9
    speed = common.positive("--scan-speed-um-s", args.scan_speed_um_s) * 1e-6
    from ..imaging import ORDERS

    order = common.choice("--order", args.order, ORDERS)
    loops = None
    if args.compare:
        files = [f for f in args.compare.split(",") if f]
        if len(files) < 2 or args.loop:
            raise ParameterError("--compare", args.compare, "two or more loop files A.toml,B.toml (without --loop)")
        loops = [common.loop_from_file(argparse.Namespace(loop=f), params) for f in files]
        params, control, spec = loops[0]
    elif args.loop:
        params, control, spec = common.loop_from_file(args, params)
    else:
        control, spec = common.loop_from_flags(args, preset)
    opts = dict(
        key=None,  # set below once the runs say whether they draw noise
        dt=dt,
        scan_speed=speed,
        lines=args.lines,
        pixels=args.pixels,
        warm_periods=args.warm_periods,
        lead_periods=args.lead_periods,
        mode=mode,
        impact=preset.impact,
    )
    recovery = _recovery(args, smp)
    if recovery is not None:
        loops = [_recovered(p, c, s, speed, recovery) for p, c, s in loops] if loops else None
        if loops:
            params, control, spec = loops[0]
        else:
            params, control, spec = _recovered(params, control, spec, speed, recovery)
    for _, _, s in loops or [(None, None, spec)]:
        if order == "independent" and s.feedforward:
            raise ParameterError("--order", order, "sequential with feedforward (it learns from the line before)")
    warm_run, run, _ = image_runs(params, smp, spec, **{k: v for k, v in opts.items() if k != "key"})
    if run.noise or warm_run.noise:  # the instrument's noise, as the tuner judges with: one key, every loop
        import jax

        opts["key"] = jax.random.key(args.seed)
    opts["order"] = order
    if not (isinstance(args.seeds, int) and args.seeds >= 1):
        raise ParameterError("--seeds", args.seeds, "a whole number of noisy images >= 1")
    if args.seeds > 1 and opts["key"] is None:
        raise ParameterError(
            "--seeds", args.seeds, "1 for a quiet image (every seed would image alike): add --temperature"
        )
    scans = 2 * args.lines if order == "sequential" else 1  # sequential scans run one after another
    est = estimate(run, params.n_modes, params.n_tones, trajectories=1 if scans > 1 else args.lines, slowdown=3.0)
    est = est._replace(steps=est.steps * scans, seconds=est.seconds * scans)
    warm_est = estimate(warm_run, params.n_modes, params.n_tones)
    est = est._replace(seconds=est.seconds + warm_est.seconds)
    if loops is not None:
        est = est._replace(seconds=est.seconds * len(loops))
    est = est._replace(seconds=est.seconds * args.seeds)  # at most: the seeds run at once
    if args.dry_run:
        return common.dry_run(args, est)
    check(est, flags="--lines/--pixels/--size-um/--scan-speed-um-s/--dt-ns", what="scan")
    if loops is not None:
        return _compare(args, preset, smp, files, loops, opts)
    bars = (
        bar(warm_run.n_steps, desc="engaging", unit="step", quiet=args.quiet),
        bar(run.n_steps * scans, desc=f"{args.lines} lines ({order})", unit="step", quiet=args.quiet),
    )
    t0 = time.perf_counter()
    ims = _images(args, params, smp, control, spec, opts, progress=bars)
    im = ims[0]
    for b in bars:
        b.update(b.total - b.n)
        b.close()
    wall = time.perf_counter() - t0
    mean = _means(ims)
    out = {
        "preset": preset.name,
        "sample": smp.name,
        "size_um": smp.size * 1e6,
        "lines": args.lines,
        "order": order,
        "pixels": args.pixels,
        "scan_speed_um_s": args.scan_speed_um_s,
        "dt_s": dt,
        "base_height_nm": height * 1e9,
        "controller": spec.form if spec is not None else "off",
        "loop_file": args.loop,
        "estimator": spec.estimator,
        **mean,
        "topography_offset_nm": im.offset_nm,
        "seeds": args.seeds,
        "per_seed": _per_seed(args, ims) if args.seeds > 1 else None,
        "recovery": None
        if recovery is None
        else {"falling_slope": recovery, "ki_lost_per_s": float(control.ki2), "loss_ratio": float(control.loss_ratio)},
        "schedule": _schedule(im),
        "noise": {"temperature_k": float(params.temperature), "detector_fm": float(params.detector_noise) * 1e15}
        | ({"seed": args.seed} if opts["key"] is not None else {}),
        "wall_s": wall,
    }
    settings = dict(
        sample=smp.name,
        size_m=smp.size,
        lines=args.lines,
        order=order,
        pixels=args.pixels,
        scan_speed_m_s=speed,
        dt_s=dt,
        warm_periods=args.warm_periods,
        lead_periods=args.lead_periods,
        mode=mode,
    )
    out["provenance"] = common.provenance_of(args, params, **settings, loop=common.loop_record(control, spec))
    if args.npz:
        arrays = {k: np.asarray(v) for k, v in im._asdict().items() if v is not None}
        np.savez(args.npz, **arrays, provenance=np.array(json.dumps(out["provenance"])))
    if args.plot:
        from ..plotting import plot_image

        plot_image(im, args.plot, title=f"{preset.name}, {smp.name}, {args.scan_speed_um_s:g} um/s")
        common.stamp(args.plot, out["provenance"])
    if args.json:
        images = {
            "topography_nm": im.topography,
            "truth_nm": im.truth,
            "amplitude_error_nm": im.error,
            "tone_phase_deg": im.tone_phase_deg,
            "tone_amplitude_nm": im.tone_amplitude,
        }
        print(json.dumps(out | {k: np.round(v, 5).tolist() for k, v in images.items()}))
    else:
        print(
            f"afmjax image: {smp.name} ({out['size_um']:g} um, {args.lines} x {args.pixels}) at "
            f"{args.scan_speed_um_s:g} um/s, {preset.name}, {spec.form.upper()} loop, {spec.estimator}"
        )
        if args.seeds > 1:
            rmse = [r["topography_rmse_nm"] for r in out["per_seed"]]
            print(
                f"  the means over {args.seeds} noisy images (seeds {args.seed}-{args.seed + args.seeds - 1}; "
                f"topography RMSE {min(rmse):.3f}-{max(rmse):.3f} nm among them):"
            )
        print(
            f"  topography RMSE {out['topography_rmse_nm']:.3f} nm ("
            + ("each image's offset" if args.seeds > 1 else f"offset {im.offset_nm:.3f} nm")
            + " removed), "
            f"mean |amplitude error| {out['amplitude_error_mean_abs_nm']:.3f} nm, "
            f"probe loss {out['probe_loss_fraction']:.3f}; {wall:.1f} s"
        )
        print(
            f"  the sample takes {out['sample_aj_per_period']:.3g} aJ per period, "
            f"{out['impulse_fn_s']:.3g} fN s an impact"
        )
        if recovery is not None:
            print(
                f"  probe-loss recovery: Ki {float(control.ki2):.4g} /s while the tip is lost (falling slope "
                f"{recovery:.3g} at {args.scan_speed_um_s:g} um/s)"
            )
        if out["schedule"] is not None:
            sched = out["schedule"]
            print(
                "  self-retuning gains over the scans: "
                + ", ".join(f"{k} {min(v):.4g}-{max(v):.4g}" for k, v in sched.items() if k != "theta")
                + f" (theta {min(sched['theta']):.2f}-{max(sched['theta']):.2f})"
            )
        for path in (args.plot, args.npz):
            if path:
                print(f"written: {path}")
    return 0


def _images(args, params, smp, control, spec, opts, progress=None) -> list:
    """The image of the loop on ``--seed`` (with ``progress``), or with ``--seeds`` N > 1 its N
    noisy images on seeds --seed, --seed + 1, ... at once (`afmjax.imaging.scan_images`)."""
    import jax

    from ..imaging import scan_image, scan_images

    if args.seeds == 1:
        return [scan_image(params, smp, control, spec, progress=progress, **opts)]
    keys = [jax.random.key(args.seed + k) for k in range(args.seeds)]
    rest = {k: v for k, v in opts.items() if k != "key"}
    return scan_images(params, smp, control, spec, keys=keys, **rest)


def _metrics(im) -> dict:
    """One image's numbers as the JSON reports them."""
    return {
        "topography_rmse_nm": im.topography_rmse_nm,
        "amplitude_error_mean_abs_nm": float(np.mean(np.abs(im.error))),
        "probe_loss_fraction": im.probe_loss_fraction,
        "sample_aj_per_period": im.sample_aj_per_period,
        "impulse_fn_s": im.impulse_fn_s,
    }


def _per_seed(args, ims) -> list:
    """Every image's `_metrics` with its seed."""
    return [_metrics(m) | {"seed": args.seed + k} for k, m in enumerate(ims)]


def _means(ims) -> dict:
    """`_metrics` averaged over the images (one image: its own)."""
    rows = [_metrics(im) for im in ims]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def _recovery(args, smp) -> float | None:
    """The falling slope ``--recover`` sizes the lost set for (None: off)."""
    from ..recovery import falling_slope

    text = str(args.recover).strip().lower()
    if text == "off":
        return None
    if text == "auto":
        return falling_slope(smp, args.lines)
    try:
        slope = float(text)
    except ValueError:
        slope = float("nan")
    if not (math.isfinite(slope) and slope > 0):
        raise ParameterError("--recover", args.recover, "auto, a falling slope > 0 (height per length) or off")
    return slope


def _recovered(params, control, spec, speed: float, slope: float):
    """(params, control, spec) with the probe-loss recovery of ``slope`` at ``speed`` [m/s]."""
    from ..recovery import recovery_ki, with_recovery

    if spec is None:
        raise ParameterError("--recover", "on", "a feedback loop (not --controller off)")
    try:
        control, spec = with_recovery(control, spec, recovery_ki(params, control, speed=speed, slope=slope))
    except ParameterError as e:
        raise ParameterError("--recover", "on", e.allowed) from None
    return params, control, spec


def _schedule(im):
    """A self-retuning loop's gains per scan (trace 0, retrace 0, ...) as lists; None for a fixed loop."""
    if im.schedule is None:
        return None
    rows = np.asarray(im.schedule, dtype=float)
    return {name: rows[:, i].tolist() for i, name in enumerate(("theta", "kp", "ki_per_s", "ff_gain"))}


COMMAND = Command("image", "raster-scan a 2-D sample with the feedback loop and save the images", add_arguments, run)


def _sample(args):
    """The shipped sample ``--sample`` names, or the measured image it is a path to."""
    from ..imaging import SAMPLES, sample

    size = common.positive("--size-um", args.size_um)
    if args.sample in SAMPLES:
        return sample(args.sample, (0.25 if size is None else size) * 1e-6)
    if not os.path.exists(args.sample):  # neither a sample's name nor a file
        raise ParameterError("--sample", args.sample, f"one of {', '.join(SAMPLES)}, or a file")
    return common.measured_sample(args.sample, args)


def _compare(args, preset, smp, files, loops, opts) -> int:
    """``image --compare``: the same sample imaged with each loop file, side by side."""
    import os

    from ..plotting import plot_image_compare

    images, rows = [], []
    for path, (params, control, spec) in zip(files, loops, strict=True):
        ims = _images(args, params, smp, control, spec, opts)  # every loop on the same seeds
        images.append(ims[0])
        rows.append(
            {"loop_file": path, "controller": spec.form}
            | _means(ims)
            | {"ki_lost_per_s": float(control.ki2) if spec.form == "hybrid" else None}
            | (
                {"per_seed": [_metrics(m) | {"seed": args.seed + k} for k, m in enumerate(ims)]}
                if args.seeds > 1
                else {}
            )
        )
    labels = [os.path.splitext(os.path.basename(f))[0] for f in files]
    out = {"preset": preset.name, "sample": smp.name, "size_um": smp.size * 1e6, "lines": args.lines}
    out |= {"pixels": args.pixels, "scan_speed_um_s": args.scan_speed_um_s, "compare": rows}
    out["provenance"] = common.provenance_of(args, loops[0][0], sample=smp.name, loop_files=files)
    if args.plot:
        title = f"{preset.name}, {smp.name}, {args.scan_speed_um_s:g} um/s"
        plot_image_compare(images, labels, args.plot, title=title)
        common.stamp(args.plot, out["provenance"])
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"afmjax image --compare: {smp.name} ({out['size_um']:g} um, {args.lines} x {args.pixels})")
    for label, r in zip(labels, rows, strict=True):
        print(
            f"  {label:16} topography RMSE {r['topography_rmse_nm']:.3f} nm, mean |amplitude error| "
            f"{r['amplitude_error_mean_abs_nm']:.3f} nm, probe loss {r['probe_loss_fraction']:.3f}, "
            f"the sample {r['sample_aj_per_period']:.3g} aJ per period"
            + ("" if r["ki_lost_per_s"] is None else f", Ki {r['ki_lost_per_s']:.3g} /s while lost")
        )
    if args.plot:
        print(f"written: {args.plot}")
    return 0
