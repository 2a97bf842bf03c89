"""What a loop does to a flat: the line-to-line pattern a self-retuning schedule reads.

    python experiments/flat_pattern.py [--lines 32] [--pixels 48] [--size-um 0.5]
        [--speed-um-s 250] [--record NAME=TUNE/results.json:METHOD ...]

A self-retuning loop (`afmjax.adaptation`) hands over to its tall set when the measured height
changes from one line to the next. On a flat sample nothing changes, so whatever the loop's
lines differ by there is the loop's own pattern: the floor under the schedule's midpoint. Each
loop images a flat of ``--size-um`` (``--lines`` lines in order, ``--pixels`` a line, the mixed
sample's settings by default) quiet and with the instrument's noise as the tuner judges with
(300 K, 100 fm/sqrt(Hz); key 0), fixed (the schedule off). Per loop the image's topography RMSE
and, per pair of consecutive (trace) lines, the RMS of their topography's difference: its median
and largest over the image. The schedule reads the same change of b + A_r - A about its
least-squares line; the topography b - A_r differs from that by the amplitude's own change.

Loops: the default tune's grad-ff, the fixed feedback-only loop tuned on the mixed sample
(`experiments/adaptive_images.py`), and each ``--record`` (a tune's pick by method). Writes
``results/flat_pattern.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402
from adaptive_images import imaging_setup, loop_control  # noqa: E402
from machine import machine_info, results_path, save_record  # noqa: E402

import afmjax  # noqa: E402

afmjax.configure_xla()

SPECIMEN_LOOP = {"kp": 4.47, "ki": 2.15e3}  # the mixed sample's own fixed loop (results/adaptive_images.json)
DEFAULT_RECORDS = (
    "default grad-ff=results/default_tune/results.json:grad-ff",
    "scatter grad-ff (ise)=results/adapt_tune_scatter/results.json:grad-ff",
    "scatter grid (topography)=results/adapt_tune_scatter_topo/results.json:grid",
    "scatter grad-ff (topography)=results/adapt_tune_scatter_topo/results.json:grad-ff",
)


def _pick(spec: str):
    label, _, rest = spec.partition("=")
    path, _, method = rest.rpartition(":")
    path = path if os.path.isabs(path) else os.path.join(os.path.dirname(os.path.dirname(results_path("x"))), path)
    with open(path) as fh:
        picks = {e["method"]: e["gains"] for e in json.load(fh)["results"]}
    return label, dict(picks[method]), spec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=32)
    ap.add_argument("--pixels", type=int, default=48)
    ap.add_argument("--size-um", type=float, default=0.5)
    ap.add_argument("--speed-um-s", type=float, default=250.0)
    ap.add_argument("--record", action="append", default=None, help="LABEL=TUNE/results.json:METHOD (repeatable)")
    ap.add_argument("--out", default=results_path("flat_pattern.json"))
    args = ap.parse_args(argv)

    import jax

    from afmjax.imaging import Sample, scan_image

    params, noisy, template, spec, opts = imaging_setup(args.speed_um_s, args.lines, args.pixels)
    size = args.size_um * 1e-6
    flat = Sample("flat", size, lambda x, y: np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape))
    loops = [("fixed, tuned on the mixed sample", SPECIMEN_LOOP, "experiments/adaptive_images.py")]
    loops += [_pick(s) for s in (args.record or DEFAULT_RECORDS)]

    rows = []
    for label, gains, source in loops:
        control = loop_control(template, gains)  # the schedule off: one compiled program for every loop
        row = {"loop": label, "source": source, "gains": gains}
        for name, p in (("quiet", params), ("noisy", noisy)):
            t0 = time.perf_counter()
            im = scan_image(p, flat, control, spec, **opts, key=jax.random.key(0))
            topo = np.asarray(im.topography)
            step = np.sqrt(np.mean(np.diff(topo, axis=0) ** 2, axis=1))  # consecutive lines' difference, RMS
            row[name] = {
                "topography_rmse_nm": float(im.topography_rmse_nm),
                "line_change_median_nm": float(np.median(step)),
                "line_change_max_nm": float(step.max()),
                "line_change_nm": step.tolist(),
                "wall_s": time.perf_counter() - t0,
            }
        rows.append(row)
        q, n = row["quiet"], row["noisy"]
        print(
            f"{label:34s} quiet {q['topography_rmse_nm']:.3f} nm, line to line {q['line_change_median_nm']:.2f} "
            f"(max {q['line_change_max_nm']:.2f}); noisy {n['topography_rmse_nm']:.3f} nm, "
            f"{n['line_change_median_nm']:.2f} (max {n['line_change_max_nm']:.2f})",
            flush=True,
        )
    settings = {k: getattr(args, k) for k in ("lines", "pixels", "size_um", "speed_um_s")}
    save_record(args.out, {"machine": machine_info(), "settings": settings, "rows": rows})
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
