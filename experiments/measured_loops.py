"""A tune's loops on every measured image at hand, paired against one of them.

    python experiments/measured_loops.py --files DIR --loops A.toml,B.toml,... --against B.toml
        [--seeds 4] [--lines 16] [--pixels 48] [--speed-um-s 250] [--out results/measured_loops.json]

``--files``: a folder of instrument files (AFMReader's tests/resources,
https://github.com/AFM-SPM/AFMReader: not part of its package, so not part of this repository).
Every file in it that afmjax reads is imaged by `afmjax image --compare` with every loop of
``--loops``, lines in order, with the instrument's noise as the tuner judges with (300 K,
100 fm/sqrt(Hz)) on ``--seeds`` keys, image k of every loop on key k. Per image and loop: the mean
topography RMSE, the time with the tip off the sample, what the sample takes, and the paired
ratio (95 % bootstrap interval over the keys) of ``--against``'s RMSE to each loop's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402
from machine import machine_info, results_path, save_record  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", required=True)
    ap.add_argument("--loops", required=True, help="loop files, comma separated")
    ap.add_argument("--against", required=True, help="the loop file (one of --loops) every ratio is of")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--lines", type=int, default=16)
    ap.add_argument("--pixels", type=int, default=48)
    ap.add_argument("--speed-um-s", type=float, default=250.0)
    ap.add_argument("--out", default=results_path("measured_loops.json"))
    args = ap.parse_args(argv)

    from afmjax.specimen import FORMATS, file_format
    from tuning.stats import paired_ratio

    loops = args.loops.split(",")
    if args.against not in loops:
        raise SystemExit(f"--against {args.against}: not one of --loops")
    files = sorted(n for n in os.listdir(args.files) if file_format(n) in FORMATS)
    rows = []
    for name in files:
        cmd = [
            *("afmjax", "image", "--sample", os.path.join(args.files, name), "--compare", ",".join(loops)),
            *("--lines", str(args.lines), "--pixels", str(args.pixels), "--scan-speed-um-s", str(args.speed_um_s)),
            *("--temperature", "300", "--detector-noise-fm", "100", "--seeds", str(args.seeds), "--json"),
        ]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode:
            print(f"  skipped {name}: {run.stderr.strip().splitlines()[-1]}", file=sys.stderr)
            continue
        out = json.loads(run.stdout)
        per = {e["loop_file"]: np.asarray([[s["topography_rmse_nm"] for s in e["per_seed"]]]) for e in out["compare"]}
        row = {"file": name, "size_um": out["size_um"], "loops": []}
        for e in out["compare"]:
            f = e["loop_file"]
            q = None if f == args.against else paired_ratio(per[args.against], per[f], robust="mean")
            row["loops"].append(
                {
                    "loop_file": f,
                    "topography_rmse_nm": e["topography_rmse_nm"],
                    "probe_loss_fraction": e["probe_loss_fraction"],
                    "sample_aj_per_period": e["sample_aj_per_period"],
                    "against_over_this": None if q is None else q["robust"],
                    "against_over_this_ci95": None if q is None else list(q["robust_ci"]),
                }
            )
            ratio = (
                ""
                if q is None
                else f"  against / this {q['robust']:.3g} [{q['robust_ci'][0]:.3g}, {q['robust_ci'][1]:.3g}]"
            )
            print(
                f"{name:26s} {f:48s} {e['topography_rmse_nm']:7.3g} nm, tip off {e['probe_loss_fraction']:.1%}{ratio}",
                flush=True,
            )
        rows.append(row)
    settings = {k: getattr(args, k) for k in ("loops", "against", "seeds", "lines", "pixels", "speed_um_s")}
    settings["files"] = os.path.basename(os.path.normpath(args.files))
    save_record(args.out, {"machine": machine_info(), "settings": settings, "rows": rows})
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
