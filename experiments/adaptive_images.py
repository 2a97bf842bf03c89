"""Self-retuning gains against fixed loops on a specimen that changes character within one image.

    python experiments/adaptive_images.py --record results/adapt_tune/results.json
        [--default-record results/default_tune/results.json] [--seeds 6] [--lines 16]
        [--pixels 48] [--size-um 0.5] [--speed-um-s 250]

The ``mixed`` sample (`afmjax.imaging`): along the slow axis a flat third, then 2 nm terraces,
then 20-30 nm particles, so that no fixed loop is right for all of it. Imaged, lines in order,
with every pick of a tune that ran ``grad-adapt`` (``--record``: ZN-PI, the grid, grad-ff and the
self-retuning grad-adapt, all tuned on one family), the default tune's grad-ff
(``--default-record``), and a fixed feedback-only loop tuned on this very specimen: the best
(Kp, Ki) of a log grid imaged with noise on selection keys that no judged image uses.

``--hand``: also the schedule with its sets chosen by hand rather than tuned on a family, to show
what the structure can do where its two sets are right for the specimen: the flat set the
default tune's grad-ff, the tall set the specimen's own fixed loop (no feedforward), the
midpoint 2 nm. It reads the specimen through that tall set, so it is no family-tuned result.

Every loop is imaged ``--seeds`` times with the instrument's noise as the tuner judges with
(300 K, 100 fm/sqrt(Hz)), image k of every loop on key k (common random numbers), and the paired
ratio of the mean topography RMSEs grad-adapt / each loop with its 95 % bootstrap interval
(`tuning.stats.paired_ratio`). Per loop also the RMSE over each third (one offset per image),
the tip's time off the sample, and for grad-adapt the schedule's weight theta per line.
Writes ``results/adaptive_images.json`` and ``docs/img/adaptive_images.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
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
REGIONS = ("flat", "terraces", "particles")  # the mixed sample's thirds along y
SELECT_KEYS = 1000  # the specimen-tuned grid selects on keys from here: none judged
GRID_KP = np.geomspace(1.0, 20.0, 7)
GRID_KI = np.geomspace(1e3, 1e5, 7)
SHORT = {"grad-ff (default tune)": "default grad-ff", "schedule by hand": "by hand"}  # the figure's row labels
SPECIMEN_SETTINGS = ("select_seeds", "lines", "pixels", "size_um", "speed_um_s")  # what the specimen grid rests on
HAND_HEIGHT = 2e-9  # the hand schedule's midpoint: between the flat third's and the particles' line changes


def _loops(record_path, default_path, finalist=None):
    """{label: gains} of the tune's picks (and the default tune's grad-ff); ``finalist`` k:
    grad-adapt's finalist k of its final pick in place of the pick (a schedule the search found
    and the fresh runs did not choose)."""
    loops = {}
    with open(record_path) as fh:
        for e in json.load(fh)["results"]:
            loops[e["method"]] = dict(e["gains"])
            if e["method"] == "grad-adapt" and finalist is not None:
                loops[e["method"]] = dict(e["final"]["finalists"][finalist]["gains"])
    if default_path:
        with open(default_path) as fh:
            picks = {e["method"]: e["gains"] for e in json.load(fh)["results"]}
        loops["grad-ff (default tune)"] = dict(picks["grad-ff"])
    return loops


def imaging_setup(speed_um_s: float, lines: int, pixels: int):
    """(quiet params, the judging's noisy params, the self-retuning control template, its spec,
    `scan_image` options) that every loop here is imaged with: the tapping preset, lines in order."""
    import afmjax as aj
    from tuning.problem import DETECTOR_NOISE, REPLICA_TEMPERATURE

    tapping = aj.get_preset("tapping")
    params = aj.replace(tapping.params, base=tapping.base_height)
    noisy = aj.replace(params, temperature=REPLICA_TEMPERATURE, detector_noise=DETECTOR_NOISE)
    template, spec = aj.make_control(
        "pi", kp=1.0, ki=1.0, setpoint=0.9, feedforward=True, ff_gain=0.0, ff_lead=0.0, ff_bandwidth=0.0, adapt=True
    )
    opts = dict(dt=8e-9, scan_speed=speed_um_s * 1e-6, lines=lines, pixels=pixels, warm_periods=800)
    return params, noisy, template, spec, opts


def loop_control(template, gains):
    # every loop on the one self-retuning spec (one compiled program): a fixed loop is the
    # schedule off (adapt_height 0), its tall set its own gains
    tall = {"kp_tall": gains.get("kp", 1.0), "ki_tall": gains.get("ki", 1.0), "adapt_height": 0.0}
    return dataclasses.replace(template, **(tall | {k: float(v) for k, v in gains.items()}))


def _regions(im, size):
    err = im.topography - im.offset_nm - im.truth
    y = im.y_nm * 1e-9 / size
    masks = (y < 1 / 3, (y >= 1 / 3) & (y < 2 / 3), y >= 2 / 3)
    return {name: float(np.sqrt(np.mean(err[m] ** 2))) for name, m in zip(REGIONS, masks, strict=True)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", default=results_path("adapt_tune/results.json"))
    ap.add_argument("--default-record", default=None)
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--select-seeds", type=int, default=3, help="noisy images per grid point for its selection")
    ap.add_argument("--lines", type=int, default=16)
    ap.add_argument("--pixels", type=int, default=48)
    ap.add_argument("--size-um", type=float, default=0.5)
    ap.add_argument("--speed-um-s", type=float, default=250.0)
    ap.add_argument("--hand", action="store_true", help="also the schedule with sets by hand (needs --default-record)")
    ap.add_argument(
        "--adapt-finalist",
        type=int,
        default=None,
        help="image grad-adapt's finalist K of its final pick instead of the pick (default: the pick)",
    )
    ap.add_argument(
        "--specimen-from",
        default=None,
        help="an earlier record of this script on the same specimen and settings: its specimen-tuned fixed loop "
        "instead of the grid again (the grid's images are keyed alike: the same loop)",
    )
    ap.add_argument("--out", default=results_path("adaptive_images.json"))
    ap.add_argument("--plot", default=os.path.join(HERE, "..", "docs", "img", "adaptive_images.png"))
    args = ap.parse_args(argv)

    import jax

    from afmjax.imaging import sample, scan_image
    from afmjax.plotting import plot_image_compare
    from tuning.stats import paired_ratio

    params, noisy, template, spec, opts = imaging_setup(args.speed_um_s, args.lines, args.pixels)
    size = args.size_um * 1e-6
    smp = sample("mixed", size)
    loops = _loops(args.record, args.default_record, args.adapt_finalist)
    if "grad-adapt" not in loops:
        raise SystemExit(f"{args.record}: no grad-adapt pick (tune with --methods ...,grad-adapt)")

    def image(gains, key):
        return scan_image(noisy, smp, loop_control(template, gains), spec, **opts, key=jax.random.key(key))

    # the fixed loop tuned on this specimen: the grid's best mean RMSE on the selection keys
    t0 = time.perf_counter()
    scores = {}
    if args.specimen_from:
        with open(args.specimen_from) as fh:
            earlier = json.load(fh)
        mine = {k: v for k, v in vars(args).items() if k in SPECIMEN_SETTINGS}
        theirs = {k: v for k, v in earlier["settings"].items() if k in SPECIMEN_SETTINGS}
        if mine != theirs:
            raise SystemExit(f"--specimen-from {args.specimen_from}: made with {theirs}, not {mine}")
        grid = earlier["specimen_grid"]
        scores = {tuple(grid["best"]): grid["best_rmse_nm"]}
    else:
        for kp in GRID_KP:
            for ki in GRID_KI:
                g = {"kp": float(kp), "ki": float(ki)}
                rmse = [image(g, SELECT_KEYS + k).topography_rmse_nm for k in range(args.select_seeds)]
                scores[(float(kp), float(ki))] = float(np.mean(rmse))
    best = min(scores, key=scores.get)
    loops["fixed, tuned on this specimen"] = {"kp": best[0], "ki": best[1]}
    if args.hand and "grad-ff (default tune)" in loops:
        flat = loops["grad-ff (default tune)"]
        tall = {"kp_tall": best[0], "ki_tall": best[1], "ff_gain_tall": 0.0, "adapt_height": HAND_HEIGHT}
        loops["schedule by hand"] = flat | tall
    grid_s = time.perf_counter() - t0
    print(
        f"specimen grid ({GRID_KP.size} x {GRID_KI.size}, {args.select_seeds} images each): Kp {best[0]:.3g}, "
        f"Ki {best[1]:.3g} /s, {scores[best]:.3f} nm; {grid_s:.0f} s",
        flush=True,
    )

    runs = {m: [] for m in loops}
    rows, first = {}, {}
    for k in range(args.seeds):
        for m, gains in loops.items():
            im = image(gains, k)
            runs[m].append(im)
            if k == 0:
                first[m] = im
    for m, ims in runs.items():
        rows[m] = {
            "method": m,
            "gains": loops[m],
            "topography_rmse_nm": float(np.mean([im.topography_rmse_nm for im in ims])),
            "regions_rmse_nm": {r: float(np.mean([_regions(im, size)[r] for im in ims])) for r in REGIONS},
            "probe_loss_fraction": float(np.mean([im.probe_loss_fraction for im in ims])),
            "per_image_rmse_nm": [im.topography_rmse_nm for im in ims],
        }
    adapt = np.asarray([rows["grad-adapt"]["per_image_rmse_nm"]])
    for m, row in rows.items():
        if m == "grad-adapt":
            continue
        ratio = paired_ratio(adapt, np.asarray([row["per_image_rmse_nm"]]))
        row["adapt_over_this"] = float(ratio["robust"])
        row["adapt_over_this_ci95"] = [float(c) for c in ratio["robust_ci"]]
    for m in ("grad-adapt", "schedule by hand"):
        if m in runs:
            theta = np.asarray([im.schedule[:, 0] for im in runs[m]])  # (seeds, scans)
            rows[m]["theta_per_line"] = theta.reshape(theta.shape[0], -1, 2).mean(axis=(0, 2)).tolist()

    print(f"{'loop':32} {'RMSE nm':>8} {'flat':>6} {'terr.':>6} {'part.':>6} {'tip off':>8}  grad-adapt / this [95 %]")
    for m, row in rows.items():
        reg = row["regions_rmse_nm"]
        ratio = ""
        if m != "grad-adapt":
            lo, hi = row["adapt_over_this_ci95"]
            ratio = f"{row['adapt_over_this']:.3f} [{lo:.3f}, {hi:.3f}]"
        print(
            f"{m:32} {row['topography_rmse_nm']:8.3f} {reg['flat']:6.3f} {reg['terraces']:6.3f} "
            f"{reg['particles']:6.3f} {row['probe_loss_fraction']:8.2%}  {ratio}"
        )
    for m in ("grad-adapt", "schedule by hand"):
        if m in rows:
            print(f"{m}'s theta per line:", np.round(rows[m]["theta_per_line"], 2).tolist())
    fixed = [m for m in rows if m not in ("grad-adapt", "fixed, tuned on this specimen", "schedule by hand")]
    best_fixed = min(fixed, key=lambda m: rows[m]["topography_rmse_nm"])
    os.makedirs(os.path.dirname(os.path.abspath(args.plot)), exist_ok=True)
    shown = [best_fixed] + [m for m in ("schedule by hand", "grad-adapt") if m in first]
    plot_image_compare(
        [first[m] for m in shown],
        [SHORT.get(m, m) for m in shown],
        args.plot,
        title=f"the mixed sample, {args.size_um:g} um at {args.speed_um_s:g} um/s, lines in order, with noise",
    )
    save_record(
        args.out,
        {
            "machine": machine_info(),
            "settings": vars(args) | {"grid_kp": GRID_KP.tolist(), "grid_ki": GRID_KI.tolist()},
            "specimen_grid": {"best": list(best), "best_rmse_nm": scores[best], "wall_s": grid_s},
            "best_fixed_from_the_family": best_fixed,
            "rows": list(rows.values()),
        },
    )
    print(f"written: {args.out}, {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
