"""Instrument files read and imaged from the command line: every format with a public example.

AFMReader's repository keeps an example file of most formats it reads (tests/resources:
https://github.com/AFM-SPM/AFMReader); they are not part of its package, so they are not
shipped here either. Put them in a folder and run

    python experiments/measured_formats.py --files DIR [--out results]

For every file it records what `afmjax.read_sample` found (the channel, pixels, pixel size,
the levelled heights' range) and images it with `afmjax image --sample FILE` (4 lines of 32
pixels in order at 250 um/s, the default PI loop), recording the exit status, the topography
RMSE and the wall time. Writes results/measured_formats.json, rendered into the docs by
experiments/render_docs.py. About a minute per file on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import time

import numpy as np
from machine import machine_info, results_path, save_record

import afmjax as aj
from afmjax.specimen import FORMATS, file_format

IMAGE = ["--lines", "4", "--pixels", "32", "--scan-speed-um-s", "250", "--json"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", required=True, help="a folder of instrument files (AFMReader's tests/resources)")
    ap.add_argument("--out", default=results_path("measured_formats.json"), help="the record to write")
    args = ap.parse_args(argv)
    names = sorted(n for n in os.listdir(args.files) if file_format(n) in FORMATS)
    rows = []
    print(
        f"{'file':26} {'channel':14} {'pixels':>9} {'nm/px':>6} {'um':>6} {'p1 nm':>7} {'p99.9 nm':>8} "
        f"{'exit':>4} {'RMSE nm':>7} {'wall s':>6}"
    )
    for name in names:
        path = os.path.join(args.files, name)
        with contextlib.redirect_stderr(io.StringIO()):
            heights, pixel = aj.specimen.read_image(path)
            smp = aj.read_sample(path)
        z = aj.specimen.level_image(heights)
        channel = smp.description.split(":")[0].partition(", channel ")[2] or "(the only one)"
        t0 = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "tuning.cli", "image", "--sample", path, *IMAGE],
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        image = json.loads(done.stdout) if done.returncode == 0 else {}
        row = dict(
            file=name,
            format=file_format(name),
            channel=channel,
            pixels=list(heights.shape),
            pixel_nm=pixel,
            size_um=smp.size / 1e-6,
            p1_nm=float(np.percentile(z, 1)),
            p999_nm=float(np.percentile(z, 99.9)),
            exit=done.returncode,
            topography_rmse_nm=image.get("topography_rmse_nm"),
            wall_s=wall,
            error=done.stderr.strip().splitlines()[-1] if done.returncode else None,
        )
        rows.append(row)
        rmse = row["topography_rmse_nm"] if row["topography_rmse_nm"] is not None else float("nan")
        print(
            f"{name:26} {channel:14} {'x'.join(map(str, row['pixels'])):>9} {pixel:6.3g} {row['size_um']:6.3g} "
            f"{row['p1_nm']:7.3g} {row['p999_nm']:8.3g} {row['exit']:4d} {rmse:7.3g} {wall:6.1f}"
        )
    save_record(args.out, dict(rows=rows, image_flags=IMAGE, machine=machine_info("AFMReader")))
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
