"""Held-out images of the tuned feedback-plus-feedforward loop against ZN-PI, and the imaging cost.

    python experiments/feedforward_images.py [--record results/tuner_comparison_lines_4.json]
        [--method grad-ff] [--lines 32] [--pixels 64]

Reads the picks of the comparison over lines (``experiments/tuner_comparison.py``: ZN-PI and a
tuned loop with feedforward), images two samples no method was tuned on with both, the lines in
order (trace then retrace, the state carried, the feedforward learning from line to line):

- ``rotated``: the 5 nm grating turned 3 deg, so that its edges move along the line from one line
  to the next (what a learned profile must follow);
- ``spheres``: three spherical caps 8 nm high, like none of the calibration surfaces;

at the tuning problem's scan speed (1 mm/s) over 4 um (the grating's pitch 1 um, the calibration
square wave's size; at 3 deg and 32 lines its edges move 6.5 nm a line), and prints and records each image's
topography RMSE and amplitude error with the ratio tuned / ZN-PI. Then the cost: one 64 x 64
image of the grating, sequential against independent (every line from the engaged state at
once), wall time and trajectory-steps. Writes ``results/feedforward_images.json`` (machine and
versions) and ``docs/img/feedforward_images.png`` (``afmjax image --compare``'s figure).

``--seeds N`` images each sample N times more with the instrument's noise on, as the tuner's
judging has it (the thermal force at 300 K, the detector's 100 fm/sqrt(Hz)), image k of both loops
on the same noise streams (key k), and records each loop's mean topography RMSE and probe loss
over them with the paired ratio tuned / ZN-PI and its 95 % bootstrap interval
(`tuning.stats.paired_ratio`): an image over an impacting orbit is one sample of the loop's
expected error, and a ratio quoted without its interval is no result.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402
from machine import machine_info, results_path, save_record  # noqa: E402

import afmjax  # noqa: E402

afmjax.configure_xla()

HERE = os.path.dirname(os.path.abspath(__file__))


def _loop(gains, problem):
    import dataclasses

    from afmjax.loop import make_control

    control, spec = make_control(
        problem["form"],
        setpoint=problem["setpoint"],
        estimator=problem["estimator"],
        lockin_bandwidth=problem["lockin_bandwidth"],
        feedforward=True,
        ff_gain=0.0,
        ff_lead=0.0,
        ff_bandwidth=0.0,
    )
    return dataclasses.replace(control, **{k: float(v) for k, v in gains.items()}), spec


def _noisy(seeds, params, loops, tuned, opts, size) -> list:
    """Each sample imaged ``seeds`` times by every loop with the instrument's noise, image k of
    every loop on key k; per sample the loops' mean topography RMSE and probe loss, the paired
    ratio tuned / ZN-PI with its interval, and every image's numbers."""
    import jax

    import afmjax as aj
    from afmjax.imaging import sample, scan_image
    from tuning.problem import DETECTOR_NOISE, REPLICA_TEMPERATURE
    from tuning.stats import paired_ratio

    noisy = aj.replace(params, temperature=REPLICA_TEMPERATURE, detector_noise=DETECTOR_NOISE)
    out = []
    for name in ("rotated", "spheres"):
        smp = sample(name, size)
        rmse = {m: [] for m in loops}
        loss = {m: [] for m in loops}
        for k in range(seeds):
            for method, (control, spec) in loops.items():
                im = scan_image(noisy, smp, control, spec, **opts, key=jax.random.key(k))
                rmse[method].append(im.topography_rmse_nm)
                loss[method].append(im.probe_loss_fraction)
        ratio = paired_ratio(np.asarray([rmse[tuned]]), np.asarray([rmse["zn"]]))
        out.append(
            {
                "sample": name,
                "seeds": seeds,
                "topography_rmse_nm": {m: float(np.mean(v)) for m, v in rmse.items()},
                "probe_loss_fraction": {m: float(np.mean(v)) for m, v in loss.items()},
                "topography_ratio_to_zn": float(ratio["robust"]),
                "topography_ratio_to_zn_ci95": [float(c) for c in ratio["robust_ci"]],
                "per_image": {"topography_rmse_nm": rmse, "probe_loss_fraction": loss},
            }
        )
        lo, hi = out[-1]["topography_ratio_to_zn_ci95"]
        print(
            f"{name:8} with noise, {seeds} images each: topography {tuned} / zn {ratio['robust']:.3g} "
            f"[{lo:.3g}, {hi:.3g}], probe loss zn {np.mean(loss['zn']):.3%}, {tuned} {np.mean(loss[tuned]):.3%}",
            flush=True,
        )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", default=results_path("tuner_comparison_lines_4.json"))
    ap.add_argument("--method", default=None, help="the tuned pick (default: the best with feedforward)")
    ap.add_argument("--lines", type=int, default=32)
    ap.add_argument("--pixels", type=int, default=64)
    ap.add_argument(
        "--size-um", type=float, default=4.0, help="side of the samples [um] (default 4: 1 um grating pitch)"
    )
    ap.add_argument("--seeds", type=int, default=0, help="noisy images per sample and loop, paired (default 0)")
    ap.add_argument("--out", default=results_path("feedforward_images.json"))
    ap.add_argument("--plot", default=os.path.join(HERE, "..", "docs", "img", "feedforward_images.png"))
    args = ap.parse_args(argv)

    import afmjax as aj
    from afmjax.imaging import sample, scan_image
    from afmjax.plotting import plot_image_compare

    with open(args.record) as fh:
        record = json.load(fh)
    results = {r["method"]: r for r in record["results"]}
    import tuning

    problem = tuning.problem_dict(tuning.make_problem(lines=4))  # the comparison's loop: form, detector, set-point
    tuned = args.method or min(
        (m for m, r in results.items() if r["gains"].get("ff_gain", 0) > 0 and m != "zn-ff"),
        key=lambda m: results[m]["objective"],
    )
    loops = {"zn": _loop(results["zn"]["gains"], problem), tuned: _loop(results[tuned]["gains"], problem)}
    params = aj.replace(aj.get_preset("tapping").params, base=aj.get_preset("tapping").base_height)
    opts = dict(dt=8e-9, scan_speed=1e-3, lines=args.lines, pixels=args.pixels, warm_periods=800)
    rows, figures = [], {}
    size = args.size_um * 1e-6
    for name in ("rotated", "spheres"):
        smp = sample(name, size)
        images = {}
        for method, (control, spec) in loops.items():
            t0 = time.perf_counter()
            images[method] = scan_image(params, smp, control, spec, **opts)
            wall = time.perf_counter() - t0
            im = images[method]
            rows.append(
                {
                    "sample": name,
                    "method": method,
                    "topography_rmse_nm": im.topography_rmse_nm,
                    "amplitude_error_rms_nm": float(np.sqrt(np.mean(im.error**2))),
                    "probe_loss_fraction": im.probe_loss_fraction,
                    "wall_s": wall,
                }
            )
        a, b = images[tuned], images["zn"]
        ratio = a.topography_rmse_nm / b.topography_rmse_nm
        rows[-1]["topography_ratio_to_zn"] = ratio
        rows[-2]["topography_ratio_to_zn"] = 1.0
        print(
            f"{name:8} topography RMSE: zn {b.topography_rmse_nm:.3f} nm, {tuned} {a.topography_rmse_nm:.3f} nm "
            f"({ratio:.3g} x ZN)",
            flush=True,
        )
        figures[name] = images
    noisy = _noisy(args.seeds, params, loops, tuned, opts, size) if args.seeds else []
    os.makedirs(os.path.dirname(os.path.abspath(args.plot)), exist_ok=True)
    plot_image_compare(
        [figures["rotated"]["zn"], figures["rotated"][tuned]],
        ["ZN-PI", tuned],
        args.plot,
        title=f"held out: the grating turned 3 deg, {args.size_um:g} um at 1 mm/s, lines in order",
    )
    # the cost of scanning in order: one 64 x 64 image of the grating, ZN-PI's loop both ways
    control, spec = _loop(results["zn"]["gains"], problem)
    plain = aj.make_control(
        problem["form"],
        kp=control.kp,
        ki=control.ki,
        setpoint=control.setpoint,
        estimator=problem["estimator"],
        lockin_bandwidth=control.lockin_bandwidth,
    )
    cost = []
    smp = sample("grating", size)
    for order in ("independent", "sequential"):
        walls = []
        for _ in range(2):  # the first compiles
            t0 = time.perf_counter()
            scan_image(params, smp, *plain, **(opts | dict(lines=64, pixels=64)), order=order)
            walls.append(time.perf_counter() - t0)
        cost.append({"order": order, "first_s": walls[0], "again_s": walls[1]})
        print(f"64 x 64 grating, {order:11}: {walls[0]:.1f} s (compiling), {walls[1]:.1f} s again", flush=True)
    save_record(
        args.out,
        {
            "machine": machine_info(),
            "settings": vars(args) | {"tuned": tuned, "scan_speed_m_s": 1e-3, "size_m": size},
            "images": rows,
            "noisy": noisy,
            "cost": cost,
        },
    )
    print(f"written: {args.out}, {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
