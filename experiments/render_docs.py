"""Render the docs' result tables from the records the experiment scripts write (results/*.json).

Run: python experiments/render_docs.py [--results DIR]. Every table of measured numbers in the
docs and the README comes from here, none is typed by hand: each record found in ``--results``
becomes ``docs/_generated/<name>.md`` (a table stamped with the machine, the versions and the
date it was measured on), which the docs pages include; the README's tuning table between its
``<!-- tuning-table -->`` markers is rewritten from ``README_TABLE`` (the default ``afmjax tune``'s). A record that is
missing leaves its rendered table as it was.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re

from machine import RESULTS
from tuner_comparison import markdown as tuning_markdown

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GENERATED = os.path.join(ROOT, "docs", "_generated")
README = os.path.join(ROOT, "README.md")
MARK = ("<!-- tuning-table:start -->", "<!-- tuning-table:end -->")
README_TABLE = "tuner_comparison_lines_4_family.json"  # the default afmjax tune's comparison


def stamp(meta: dict, name: str, command: str) -> str:
    """One line saying where a table's numbers come from."""
    versions = ", ".join(
        f"{k} {meta[k]}" for k in ("python", "jax", "numpy", "afmjax", "optax", "numba", "scipy") if meta.get(k)
    )
    flags = meta.get("xla_flags") or "XLA's defaults"
    return (
        f"*Measured {meta.get('time', '?')} on {meta.get('machine', '?')} ({meta.get('cpus', '?')} CPUs; "
        f"{versions}; XLA_FLAGS: `{flags}`) by `{command}`; rendered from `results/{name}` by "
        "`python experiments/render_docs.py`.*"
    )


def fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.4g}"
    if isinstance(value, list | tuple):
        return " / ".join(fmt(v) for v in value)
    return str(value).replace("|", "\\|")


def table(rows: list[dict], columns: list[str] | None = None) -> str:
    """A markdown table of ``rows`` over ``columns`` (default: every scalar field, first seen first)."""
    if columns is None:
        columns = []
        for r in rows:
            columns += [k for k, v in r.items() if k not in columns and not isinstance(v, dict | list)]
    lines = ["| " + " | ".join(c.replace("_", " ") for c in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _tuning(record: dict) -> str:
    results = record["results"]
    ref = next((m for m in ("cma-4x", "cma") if any(r["method"] == m for r in results)), None)
    settings = record.get("settings", {})
    lines = [tuning_markdown(results, ref), ""]
    budget = record.get("budget_aJ_per_period")
    noise = "the instrument's noise (thermal 300 K, detector 100 fm/sqrt(Hz))"
    from tuning.cli.options import parse_envelope

    # records from before the envelope carry no such setting: they selected on the problem alone
    envelope = parse_envelope(settings.get("envelope", "off"), settings.get("lines", 1))
    from tuning.family import FAMILY_AXES, parse_family

    # records from before the family carry no such setting: their runs scanned the shapes as given
    family = parse_family(settings.get("family", "off"), settings.get("lines", 1))
    if family is not None:
        ranges = ", ".join(f"{a} {getattr(family, a)[0]:g}-{getattr(family, a)[1]:g}" for a in FAMILY_AXES)
        noise += f"; every run (judging, selecting) its own specimen drawn from the family ({ranges})"
    if envelope is not None:
        noise += (
            f"; the tuners selected on the problem and its envelope's corner ({envelope[0]:g}x the speed, "
            f"{envelope[1]:g}x the heights)"
        )
    lines.append(
        f"{settings.get('replicas', '?')} judging replicas per surface with {noise}; sample budget "
        f"{budget:.3g} aJ per period (ZN-PI without Q-control, its largest surface); "
        f"the whole comparison took {record.get('wall_s', float('nan')):.0f} s."
        if budget is not None
        else f"{settings.get('replicas', '?')} judging replicas per surface; the whole comparison "
        f"took {record.get('wall_s', float('nan')):.0f} s."
    )
    return "\n".join(lines)


def _images(record: dict) -> str:
    rows = [
        {k: r.get(k) for k in ("sample", "method", "topography_rmse_nm", "topography_ratio_to_zn")}
        | {"amplitude error RMS [nm]": r["amplitude_error_rms_nm"], "wall [s]": r["wall_s"]}
        for r in record["images"]
    ]
    s = record["settings"]
    size = s.get("size_um", 1.0)
    text = [table(rows), "", f"{s['lines']} x {s['pixels']} pixels of {size:g} um at 1 mm/s, 8 ns steps.", ""]
    noisy = [
        {
            "sample": r["sample"],
            "images a loop": r["seeds"],
            "topography RMSE [nm], ZN-PI / tuned": [r["topography_rmse_nm"]["zn"], r["topography_rmse_nm"][s["tuned"]]],
            "tuned / ZN-PI": r["topography_ratio_to_zn"],
            "95 % interval": r["topography_ratio_to_zn_ci95"],
            "probe loss, ZN-PI / tuned": [r["probe_loss_fraction"]["zn"], r["probe_loss_fraction"][s["tuned"]]],
        }
        for r in record.get("noisy", [])
    ]
    if noisy:
        text += [
            "With the instrument's noise (300 K, 100 fm/sqrt(Hz)), every loop's image k on the same noise streams; "
            "the ratio of the mean RMSEs, with its paired bootstrap interval:",
            "",
            table(noisy, list(noisy[0])),
            "",
        ]
    cost = [
        {"64 x 64 grating": c["order"], "first [s] (compiling)": c["first_s"], "again [s]": c["again_s"]}
        for c in record["cost"]
    ]
    return "\n".join(text + [table(cost)])


def _fit(record: dict) -> str:
    head = ["curve", "points", "fitted", "value +- 1 sigma", "truth", "error"]
    head += ["afmjax: sweeps + with tangents, wall [s], starts"]
    head += ["SciPy FD: sweeps, wall [s], value"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in record["rows"]:
        for f in r["fit"]:
            s = r.get("scipy")
            scipy = "-" if s is None else f"{s['sweeps']}, {s['wall_s']:.1f}, {s['values'][f]:.4g}"
            held = f in r.get("undetermined", [])
            status = "" if r.get("converged", True) else " (not converged)"
            if r.get("misfit"):
                status += f" (misfit: lag-1 {r['misfit']['serial_r']:.2f}, sigmas x{r['misfit']['inflation']:.2f})"
            cells = [
                f"{r['case']} ({r['heights_nm'][0]:.4g} -> {r['heights_nm'][1]:.4g} nm)",
                str(r["points"]),
                f,
                f"{r['values'][f]:.4g} held: undetermined" if held else f"{r['values'][f]:.4g} +- {r['sigma'][f]:.2g}",
                f"{r['truth'][f]:.4g}",
                "-"
                if held
                else f"{r['error_pct'][f]:+.2f} %"
                + (f" ({r['error_sigma'][f]:+.1f} sigma)" if "error_sigma" in r else ""),
                f"{r['sweeps']} + {r.get('jacobians', 0)}, {r['wall_s']:.1f}, {r.get('starts', 1)}" + status,
                scipy,
            ]
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _split(record: dict) -> str:
    def ci(r, key):
        lo, hi = r[key + "_ci95"]
        return f"{r[key]:.3g} [{lo:.3g}, {hi:.3g}]"

    rows = [
        {
            "condition": r["condition"],
            "method": r["method"],
            "ISE x ZN-PI [95 % CI]": ci(r, "ise_ratio_to_zn"),
            "ISE x ZN-PI per surface": " / ".join(f"{v:.3g}" for v in r["ise_ratio_per_surface"]),
            "topography RMSE x ZN-PI [95 % CI]": ci(r, "topography_ratio_to_zn"),
            "lifted off the square [%]": f"{100 * r['square_probe_loss_fraction']:.3g}",
        }
        for r in record["rows"]
        if r["method"] != "zn"
    ]
    zn = {r["condition"]: r["square_probe_loss_fraction"] for r in record["rows"] if r["method"] == "zn"}
    note = "ZN-PI lifted off the square " + ", ".join(f"{100 * v:.3g} % ({k})" for k, v in zn.items()) + "."
    return "\n".join([table(rows), "", f"{record['settings']['replicas']} replicas per surface, fresh noise. {note}"])


def _step(record: dict) -> str:
    steps = table(record["steps"], ["what", "batch", "ns_per_trajectory_step", "x_plain", "compiles", "compile_s"])
    gen = table(record["noise"], ["what", "batch", "ns_per_normal"])
    return f"{steps}\n\nThe noise's generation alone, a record's draws at a time:\n\n{gen}"


def _adaptive(record: dict) -> str:
    import numpy as np

    from tuning.stats import paired_ratio

    per = {r["method"]: np.asarray([r["per_image_rmse_nm"]]) for r in record["rows"]}
    hand = per.get("schedule by hand")
    rows = []
    for r in record["rows"]:
        reg = " / ".join(f"{r['regions_rmse_nm'][k]:.3g}" for k in ("flat", "terraces", "particles"))
        ci = r.get("adapt_over_this_ci95")
        ratio = "-" if ci is None else f"{r['adapt_over_this']:.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"
        rows.append(
            {
                "loop": r["method"],
                "topography RMSE [nm]": r["topography_rmse_nm"],
                "flat / terraces / particles [nm]": reg,
                "tip off the sample": f"{r['probe_loss_fraction']:.2%}",
                "grad-adapt / this [95 %]": ratio,
            }
        )
        if hand is not None:  # the same pairing for the schedule set by hand, from the images' RMSEs
            q = paired_ratio(hand, per[r["method"]])
            lo, hi = q["robust_ci"]
            mine = r["method"] == "schedule by hand"
            rows[-1]["by hand / this [95 %]"] = "-" if mine else f"{q['robust']:.3g} [{lo:.3g}, {hi:.3g}]"
    s = record["settings"]
    weights = {r["method"]: r["theta_per_line"] for r in record["rows"] if "theta_per_line" in r}
    return "\n".join(
        [
            table(rows, list(rows[0])),
            "",
            f"{s['lines']} x {s['pixels']} pixels of {s['size_um']:g} um at {s['speed_um_s']:g} um/s, lines in order, "
            f"8 ns steps; {s['seeds']} images a loop with the instrument's noise (300 K, 100 fm/sqrt(Hz)), image k of "
            f"every loop on key k; the specimen's own fixed loop the best of a {len(s['grid_kp'])} x "
            f"{len(s['grid_ki'])} (Kp, Ki) grid on {s['select_seeds']} images a point on keys no judged image uses. "
            "The schedule's weight theta per line (mean of trace and retrace over the images): "
            + "; ".join(f"{m} " + ", ".join(f"{t:.2f}" for t in w) for m, w in weights.items())
            + ".",
        ]
    )


def _rows(columns=None):
    return lambda record: table(record["rows"], columns)


# record -> (title, the command that writes it, how its table is made)
def _budget(record: dict) -> str:
    d = record["dry_run"]
    head = (
        f"`--dry-run` ({d['wall_s']:.0f} s, its calibrating iteration {d['iteration_s']:.3g} s, racing "
        f"{d['race_iteration_s']:.3g} s): expected {d['total_warm_s'] / 60:.3g} min with the compile cache warm, "
        f"{d['total_cold_s'] / 60:.3g} min cold.\n\n"
    )

    def ci(value, bounds):
        return "-" if value is None else f"{value:.3g} [{bounds[0]:.3g}, {bounds[1]:.3g}]"

    rows = [
        "| --time-budget [min] | wall [min] | grad-ff iterations run / planned | grad-ff x ZN-PI | held out | "
        "within the sample budget |",
        "|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        it = r["iterations"] or ["-", "-"]
        rows.append(
            f"| {r['budget_min']:g} | {r['wall_s'] / 60:.2f} | {it[0]} / {it[1]} | "
            f"{ci(r['ratio_to_zn'], r['ratio_to_zn_ci95'])} | "
            f"{ci(r['held_out_ratio_to_zn'], r['held_out_ratio_to_zn_ci95'])} | {r['within_budget']} |"
        )
    return head + "\n".join(rows)


def _formats(record: dict) -> str:
    rows = [
        "| file | format | channel | pixels | nm / pixel | width [um] | levelled heights p1 / p99.9 [nm] | "
        "afmjax image exit | topography RMSE [nm] | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        rmse = "-" if r["topography_rmse_nm"] is None else f"{r['topography_rmse_nm']:.3g}"
        rows.append(
            f"| {r['file']} | {r['format']} | {r['channel']} | {r['pixels'][0]} x {r['pixels'][1]} | "
            f"{r['pixel_nm']:.4g} | {r['size_um']:.4g} | {r['p1_nm']:.3g} / {r['p999_nm']:.3g} | {r['exit']} | "
            f"{rmse} | {r['wall_s']:.1f} |"
        )
    flags = " ".join(record["image_flags"])
    return f"Each imaged by `afmjax image --sample FILE {flags}`.\n\n" + "\n".join(rows)


def _specimen(record: dict) -> str:
    def ci(d, key):
        return "-" if not d or key not in d else f"{d[key]:.3g} [{d[key + '_ci95'][0]:.3g}, {d[key + '_ci95'][1]:.3g}]"

    def loss(d):
        return "-" if not d else f"{100 * max(d['probe_loss_fraction']):.2g}"

    tuned = record["tuned"]
    head = (
        f"Tuned (objective: {tuned.get('objective', 'ise')}) on `{tuned['file']}` ({tuned['description']}) at "
        f"{record['speed_um_s']:g} um/s: "
        f"{tuned['problem']['scan_lines']} lines, selected on {', '.join(tuned['problem']['selected'])}, "
        f"held out {', '.join(tuned['problem']['held_out'])} (fresh noise streams); the tune took "
        f"{tuned['wall_s']:.0f} s. `loop-…` is the default tune's loop (tuned on the calibration lines), judged "
        "on the same runs. Every other image: ZN-PI and the default loop on its blocks, both halves.\n\n"
    )
    rows = [
        "| image | method | Kp | Ki [1/s] | ISE x ZN [95 % CI] | topography x ZN | held out: ISE x ZN | "
        "held out: topography x ZN | topography RMSE [nm] (held out) | tip off the sample [%] (held out) | "
        "sample [aJ per period] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for part in [tuned, *record["others"]]:
        for r in part["results"]:
            p, h = r["problem"], r.get("held_out")
            rmse = " / ".join(f"{v:.3g}" for v in (h or p)["topography_rmse_nm"])
            diss = max((h or p)["dissipation_aJ_per_period"])
            rows.append(
                f"| {part['file']} | {r['method']} | {r['gains']['kp']:.3g} | {r['gains']['ki']:.3g} | "
                f"{ci(p, 'ratio_to_zn')} | {ci(p, 'topography_ratio_to_zn')} | {ci(h, 'ratio_to_zn')} | "
                f"{ci(h, 'topography_ratio_to_zn')} | {rmse} | {loss(h or p)} | {diss:.3g} |"
            )
    return head + "\n".join(rows)


def _which(final: dict, search: dict) -> str:
    """Whether the final pick is the search's own best, another finalist or ZN-PI's loop."""
    if final.get("incumbent") is not None and final.get("picked") == final["incumbent"]:
        return "ZN-PI's loop"
    return "yes" if final["gains"] == search["gains"] else "no"


def _seeds(record: dict) -> str:
    def ci(value, bounds):
        return f"{value:.3g} [{bounds[0]:.3g}, {bounds[1]:.3g}]"

    rows = [
        "| seed | final pick: Kp / Ki [1/s] / L | x ZN-PI [95 % CI] | held out x ZN-PI [95 % CI] | the search's own "
        "best? | within the sample budget | the search's own best: x ZN-PI / held out |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        f, s, g = r["final"], r["search"], r["final"]["gains"]
        rows.append(
            f"| {r['seed']} | {g['kp']:.3g} / {g['ki']:.3g} / {g.get('ff_gain', float('nan')):.2f} | "
            f"{ci(f['ratio'], f['ci95'])} | {ci(f['held_out'], f['held_out_ci95'])} | "
            f"{_which(f, s)} | "
            f"{f['within_budget']} | {s['ratio']:.3g} / {s['held_out']:.3g} |"
        )
    lines = []
    for which, label in (("final", "final pick"), ("search", "the search's own best")):
        m = record["summary"][which]
        lines.append(
            f"- {label}: median {m['median']:.3g} x ZN-PI, seeds from -{100 * m['below']:.0f} % to "
            f"+{100 * m['above']:.0f} % of it; held out median {m['held_out_median']:.3g}, worst "
            f"{m['held_out_worst']:.3g}"
        )
    return "\n".join(rows) + "\n\n" + "\n".join(lines)


def _finalists(record: dict) -> str:
    rows = [
        "| seed | finalist | picked | selecting | fresh | x ZN-PI [95 % CI] | held out x ZN-PI [95 % CI] "
        "| Kp / Ki [1/s] / L |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        g = r["gains"]
        rows.append(
            f"| {r['seed']} | {r['finalist']} | {'**yes**' if r['picked'] else ''} | {r['selecting']:.3g} | "
            f"{r['fresh']:.3g} | {r['ratio']:.3g} [{r['ci95'][0]:.3g}, {r['ci95'][1]:.3g}] | "
            f"{r['held_out']:.3g} [{r['held_out_ci95'][0]:.3g}, {r['held_out_ci95'][1]:.3g}] | "
            f"{g['kp']:.3g} / {g['ki']:.3g} / {g['ff_gain']:.2f} |"
        )
    s = record["summary"]
    lines = [
        f"- {label}: median {s[key]['median']:.3g} x ZN-PI, seeds from {100 * s[key]['below']:+.0f} % to "
        f"{100 * s[key]['above']:+.0f} % of it, held out worst {s[key + '_held_out_worst']:.3g}"
        for key, label in (("picks", "the final picks"), ("oracle", "each seed's best judged finalist (an oracle)"))
    ]
    seeds = len({r["seed"] for r in record["rows"]})
    lines.append(f"- the final pick is its seed's best judged finalist on {s['pick_is_best']} seeds of {seeds}")
    return "\n".join(rows) + "\n\n" + "\n".join(lines)


def _flat_pattern(record: dict) -> str:
    rows = []
    for r in record["rows"]:
        g = r["gains"]
        ff = f" / L {g['ff_gain']:.2f}" if g.get("ff_gain") else ""
        row = {"loop": r["loop"], "Kp / Ki [1/s]": f"{g['kp']:.3g} / {g['ki']:.3g}{ff}"}
        for name in ("quiet", "noisy"):
            q = r[name]
            row[f"{name}: RMSE [nm]"] = f"{q['topography_rmse_nm']:.3g}"
            row[f"{name}: line to line, median (max) [nm]"] = (
                f"{q['line_change_median_nm']:.2f} ({q['line_change_max_nm']:.2f})"
            )
        rows.append(row)
    s = record["settings"]
    return (
        table(rows, list(rows[0]))
        + f"\n\nA flat of {s['size_um']:g} um, {s['lines']} x {s['pixels']} pixels at {s['speed_um_s']:g} um/s, "
        "lines in order, each loop fixed (the schedule off); noisy: 300 K, 100 fm/sqrt(Hz), key 0. Line to line: "
        "the RMS of two consecutive lines' topography difference."
    )


def _measured_loops(record: dict) -> str:
    s = record["settings"]
    against = os.path.basename(s["against"])
    rows = []
    for r in record["rows"]:
        for e in r["loops"]:
            ci = e["against_over_this_ci95"]
            rows.append(
                {
                    "image": f"{r['file']} ({r['size_um']:.3g} um)",
                    "loop": "/".join(e["loop_file"].split("/")[-3::2]),
                    "topography RMSE [nm]": f"{e['topography_rmse_nm']:.3g}",
                    "tip off": f"{e['probe_loss_fraction']:.1%}",
                    "sample [aJ/period]": f"{e['sample_aj_per_period']:.3g}",
                    f"{against} / this [95 %]": "-"
                    if ci is None
                    else f"{e['against_over_this']:.3g} [{ci[0]:.3g}, {ci[1]:.3g}]",
                }
            )
    return table(rows, list(rows[0])) + (
        f"\n\n{s['lines']} lines in order, {s['pixels']} pixels, {s['speed_um_s']:g} um/s, each image's own size; "
        f"{s['seeds']} images a loop with the instrument's noise (300 K, 100 fm/sqrt(Hz)), "
        "image k of every loop on key k."
    )


RECORDS = {
    "tuner_comparison.json": (
        "Every tuning method on the one-line problem, judged on the same runs",
        "python experiments/tuner_comparison.py --lines 1 --methods zn,zn-thesis,simc,grid,grad,grad-q",
        _tuning,
    ),
    "tuner_comparison_lines_4.json": (
        "Every method over 4 lines, feedback alone and with line-to-line feedforward (the default afmjax tune, "
        "and grad)",
        "python experiments/tuner_comparison.py --lines 4 --methods zn,zn-ff,grid,grad,grad-ff",
        _tuning,
    ),
    "tuner_comparison_lines_4_family.json": (
        "The default afmjax tune's methods over 4 lines, every run its own specimen of the default family",
        "python experiments/tuner_comparison.py --lines 4 --methods zn,zn-ff,grid,grad-ff "
        "--record results/tuner_comparison_lines_4_family.json",
        _tuning,
    ),
    "feedforward_images.json": (
        "Held-out images, lines in order: ZN-PI against the tuned feedforward loop; the cost of scanning in order",
        "python experiments/feedforward_images.py",
        _images,
    ),
    "feedforward_images_family.json": (
        "The same images with the family-tuned loop (the default tune's comparison over the family)",
        "python experiments/feedforward_images.py --record results/tuner_comparison_lines_4_family.json "
        "--out results/feedforward_images_family.json --plot docs/img/feedforward_images_family.png",
        _images,
    ),
    "feedforward_images_family_noisy.json": (
        "The same images with the instrument's noise, several a loop, paired (the family-tuned loop)",
        "python experiments/feedforward_images.py --record results/tuner_comparison_lines_4_family.json --seeds 8 "
        "--out results/feedforward_images_family_noisy.json --plot /tmp/feedforward_images_noisy.png",
        _images,
    ),
    "bench_cli.json": (
        "The afmjax console script, whole commands (no compile cache)",
        "python experiments/bench_cli.py",
        _rows(["command", "tree", "best_s", "median_s", "walls_s"]),
    ),
    "bench_cli_tune.json": (
        "The default afmjax tune, whole, its compile cache empty (cold) then filled by that run (warm)",
        "python experiments/bench_cli.py --default-tune --tree before=DIR --repeat 1",
        _rows(["command", "tree", "cold_s", "warm_s", "grad_ff_x_zn", "held_out_x_zn"]),
    ),
    "bench_cli_tune_log.json": (
        "The default afmjax tune cold then warm, with JAX's compile log: programs compiled, cache hits, seconds",
        "python experiments/bench_cli.py --default-tune --compile-log --repeat 1",
        _rows(
            ["tree", "cold_s", "cold_compiles", "cold_compile_s", "cold_trace_s", "warm_s", "warm_compiles"]
            + ["warm_cache_hits", "warm_compile_s", "warm_trace_s", "warm_lower_s", "grad_ff_x_zn"]
        ),
    ),
    "bench_compile.json": (
        "The default tune's programs before they run: tracing, lowering, compiling (best of the runs, no cache)",
        "python experiments/bench_compile.py --tree before=DIR",
        _rows(["program", "tree", "trace_s", "lower_s", "compile_s", "first_run_s", "run_s", "value"]),
    ),
    "bench_simulate.json": (
        "One trajectory and batches at a fixed base, against SciPy and numba",
        "python experiments/bench_simulate.py",
        _rows(["method", "xla", "ns_per_step", "impact_time_error_us", "wall_s"]),
    ),
    "bench_tuning_quick.json": ("The tuning workload (quick)", "python experiments/bench_tuning.py --quick", _rows()),
    "bench_sweep.json": (
        "A sweep's two layouts: each point's replicas inside a vmap over the points, or the points inside every run",
        "python experiments/bench_sweep.py",
        _rows(["case", "outside_ns_per_trajectory_step", "inside_ns_per_trajectory_step", "speedup", "identical"]),
    ),
    "bench_tuning_cli.json": (
        "afmjax sweep --grid 16 --replicas 2 from the command line: 600 less 60 periods, no compile cache",
        "python experiments/bench_tuning.py --cli-only",
        _rows(["part", "xla", "wall_60_s", "wall_600_s", "ns_per_trajectory_step"]),
    ),
    "bench_step.json": (
        "One closed-loop step on the tuner's runs: lines in order, feedforward, noise, against the plain scan",
        "python experiments/bench_step.py",
        _step,
    ),
    "bench_lanes.json": (
        "A batch of trajectories as it is and padded to whole vector lanes (8 float32 a vector under the AVX cap)",
        "python experiments/bench_lanes.py --repeat 9",
        _rows(
            ["shape", "runs", "padded_to", "plain_us_per_step", "padded_us_per_step", "speedup", "identical"]
            + ["plain_ns_per_trajectory_step", "padded_ns_per_trajectory_step"]
        ),
    ),
    "recovery_images.json": (
        "Probe-loss recovery: the default tune's grad-ff with and without it, beside ZN-PI, on every measured "
        "image and two synthetic ones (16 lines in order, 48 pixels, 250 um/s, 4 noisy images a loop)",
        "python experiments/recovery_images.py --files DIR --loops DIR/loops",
        _rows(
            ["sample", "size_um", "falling_slope", "loop", "ki_lost_per_s", "topography_rmse_nm", "x_zn", "x_zn_ci95"]
            + ["probe_loss_fraction", "sample_aj_per_period", "impulse_fn_s"]
        ),
    ),
    "bench_image.json": (
        "A 64 x 64 image of the grating, lines in order against independent lines, and what it is made of",
        "python experiments/bench_image.py",
        _rows(
            ["order", "variant", "first_s", "wall_s", "x_independent", "compiles", "compile_s", "topography_rmse_nm"]
        ),
    ),
    "image_speed.json": ("Image error against scan speed", "python experiments/image_speed.py", _rows()),
    "adaptive_images.json": (
        "Self-retuning gains against fixed loops on the mixed sample (flat, 2 nm terraces, 20-30 nm particles); "
        "the tune's loops over heights 0.3-6x, drift 0-5 % of the line per line",
        "python experiments/adaptive_images.py --record results/adapt_tune_drift/results.json "
        "--default-record results/default_tune/results.json --hand",
        _adaptive,
    ),
    "adaptive_images_jitter.json": (
        "The same with the loops tuned over lines whose heights change from line to line (jitter)",
        "python experiments/adaptive_images.py --record results/adapt_tune_jitter/results.json "
        "--default-record results/default_tune/results.json --hand --out results/adaptive_images_jitter.json "
        "--plot /tmp/adaptive_images_jitter.png",
        _adaptive,
    ),
    "adaptive_images_surge.json": (
        "Tuned over runs that change within the run (their later lines 2-6x taller, surge): grad-adapt's "
        "two-set finalist with the best selecting score, which the fresh runs did not pick",
        "python experiments/adaptive_images.py --record results/adapt_tune_surge/results.json "
        "--default-record results/default_tune/results.json --hand --specimen-from results/adaptive_images.json "
        "--adapt-finalist 0 --out results/adaptive_images_surge.json --plot /tmp/adaptive_images_surge.png",
        _adaptive,
    ),
    "adaptive_images_scatter.json": (
        "Tuned over runs whose later lines stop repeating (8 lines; the later four 2-6x taller and each "
        "its own factor in 1 +- 0.5-0.9, scatter): grad-adapt's pick, two sets apart",
        "python experiments/adaptive_images.py --record results/adapt_tune_scatter/results.json "
        "--default-record results/default_tune/results.json --hand --specimen-from results/adaptive_images.json "
        "--out results/adaptive_images_scatter.json --plot /tmp/adaptive_images_scatter.png",
        _adaptive,
    ),
    "adaptive_images_scatter_topo.json": (
        "The same family tuned on the topography (--objective topography): grad-adapt's pick",
        "python experiments/adaptive_images.py --record results/adapt_tune_scatter_topo/results.json "
        "--default-record results/default_tune/results.json --hand --specimen-from results/adaptive_images.json "
        "--out results/adaptive_images_scatter_topo.json --plot /tmp/adaptive_images_scatter_topo.png",
        _adaptive,
    ),
    "flat_pattern.json": (
        "What each loop does to a flat: its own line-to-line pattern, the floor under the schedule's midpoint",
        "python experiments/flat_pattern.py",
        _flat_pattern,
    ),
    "measured_loops_scatter_topo.json": (
        "The scatter family's topography-tuned loops and the default tune's on the measured images",
        "python experiments/measured_loops.py --files AFMReader/tests/resources --loops "
        "results/default_tune/loops/zn.toml,results/default_tune/loops/grad-ff.toml,"
        "results/adapt_tune_scatter_topo/loops/grid.toml,results/adapt_tune_scatter_topo/loops/grad-ff.toml,"
        "results/adapt_tune_scatter_topo/loops/grad-adapt.toml --against "
        "results/adapt_tune_scatter_topo/loops/grad-adapt.toml --out results/measured_loops_scatter_topo.json",
        _measured_loops,
    ),
    "fit_apd.json": ("Fitting synthetic APD curves", "python experiments/fit_apd.py", _fit),
    "time_budget.json": (
        "The default tune under a time budget (each run a fresh process, the compile cache warm)",
        "python experiments/time_budget.py",
        _budget,
    ),
    "measured_formats.json": (
        "Instrument files read and imaged (AFMReader's public example files)",
        "python experiments/measured_formats.py --files DIR",
        _formats,
    ),
    "specimen_tune.json": (
        "Tuned on a measured specimen: the held-out row blocks; the default tune's loop on every image",
        "python experiments/specimen_tune.py --files DIR --default-loop tuned/loop.toml",
        _specimen,
    ),
    "specimen_tune_family.json": (
        "The family-tuned default loop (the comparison's grad-ff) on every measured image, beside ZN-PI",
        "python experiments/specimen_tune.py --files DIR --default-loop grad-ff.toml --methods zn "
        "--out results/specimen_tune_family.json",
        _specimen,
    ),
    "tune_seeds.json": (
        "The default tune's grad-ff over seeds: the final pick on fresh runs beside the search's own best",
        "python experiments/tune_seeds.py --seeds 0,1,2,3,4",
        _seeds,
    ),
    "tune_seeds_chains_to_the_end.json": (
        "The same with every chain run to the end (two chains of 16 steps, no race)",
        'python experiments/tune_seeds.py --args "--steps 16 --race-fraction 1" '
        "--record results/tune_seeds_chains_to_the_end.json",
        _seeds,
    ),
    "tune_seeds_screen.json": (
        "Screened first: 128 points of the box on one run per surface, chains from the best (seeds 0-2)",
        'python experiments/tune_seeds.py --args "--screen 128 --learning-rate 0.3 --steps 12" '
        "--record results/tune_seeds_screen.json",
        _seeds,
    ),
    "tune_seeds_screen_scaled.json": (
        "Screened first, the envelope's parts as ratios to ZN-PI's objective on each",
        'python experiments/tune_seeds.py --args "--screen 128 --learning-rate 0.3 --steps 12" '
        "--record results/tune_seeds_screen_scaled.json",
        _seeds,
    ),
    "tune_seeds_family.json": (
        "Tuned over the family alone (every run its own specimen, no envelope corner): seed 0",
        'python experiments/tune_seeds.py --seeds 0 --args "--envelope off" --record results/tune_seeds_family.json',
        _seeds,
    ),
    "tune_seeds_family_corner.json": (
        "Tuned over the family and the envelope's corner (the default): five seeds",
        "python experiments/tune_seeds.py --record results/tune_seeds_family_corner.json",
        _seeds,
    ),
    "tune_seeds_steps_8.json": (
        "The same with 8 search steps instead of 12 (a race of 3, then 5): seeds 0-2, stopped there",
        'python experiments/tune_seeds.py --args "--steps 8" --record results/tune_seeds_steps_8.json',
        _seeds,
    ),
    "stall_rule.json": (
        "Stopping a stalled chain, replayed on the five seeds' search paths (no stopping rule when they ran)",
        "python experiments/stall_rule.py --record results/tune_seeds_base.json --stall 3,4,5",
        _rows(["stall", "seed", "continued", "best_at", "saved_fraction", "pick_unchanged", "ratio", "held_out"]),
    ),
    "finalists_judged.json": (
        "Every finalist of the five seeds' final picks judged (stall 3, the default): the picks against the best",
        "python experiments/finalists_judged.py",
        _finalists,
    ),
    "tune_seeds_stall.json": (
        "Seed 4 run with its chains ended after 3 iterations without a new best (the default now)",
        'python experiments/tune_seeds.py --seeds 4 --args "--stall 3" --record results/tune_seeds_stall.json',
        _seeds,
    ),
    "tune_seeds_directions_2.json": (
        "Two smoothing directions instead of four (5 evaluations an iteration), chains ended on a stall of 3: "
        "seeds 0-2, stopped there",
        'python experiments/tune_seeds.py --args "--directions 2 --stall 3" '
        "--record results/tune_seeds_directions_2.json",
        _seeds,
    ),
    "tune_seeds_race_4x2.json": (
        "Four raced chains of two smoothing pairs each instead of two of four (the race's cost the same), "
        "continued on four pairs, stall 3: seeds 0-2, stopped there",
        'python experiments/tune_seeds.py --args "--starts 4 --race-directions 2 --stall 3" '
        "--record results/tune_seeds_race_4x2.json",
        _seeds,
    ),
    "tune_seeds_span_16.json": (
        "grad-ff's screen over a box twice as wide (x/÷ 16 about ZN-PI's point and the untuned feedforward), "
        "stall 3: seeds 0-1, stopped there",
        'python experiments/tune_seeds.py --seeds 0,1,2 --screen-span 16 --args "--stall 3" '
        "--record results/tune_seeds_span_16.json",
        _seeds,
    ),
    "tune_seeds_select_4.json": (
        "Selecting on 4 runs a surface instead of 8 (the search's work about halved), chains ended on a stall of 3: "
        "seeds 0-1, stopped there",
        'python experiments/tune_seeds.py --seeds 0,1,2 --args "--select-replicas 4" '
        "--record results/tune_seeds_select_4.json",
        _seeds,
    ),
    "step_fidelity.json": (
        "grad-ff's screen points scored at coarser time steps: does the ranking hold? (24 points, 8 runs a surface)",
        "python experiments/step_fidelity.py --dt-ns 8,12,16",
        _rows(["dt", "spearman", "ratio_median", "ratio_range", "heat_ratio_median", "top8_kept", "wall_s"]),
    ),
    "held_out_split.json": (
        "The held-out conditions one at a time: the picks over 4 lines against ZN-PI",
        "python experiments/held_out_split.py",
        _split,
    ),
}


def render(results: str = RESULTS, out: str = GENERATED, readme: str = README) -> list[str]:
    """Render every record found in ``results`` into ``out``; returns the names rendered."""
    os.makedirs(out, exist_ok=True)
    done = []
    for name, (title, command, make) in RECORDS.items():
        path = os.path.join(results, name)
        if not os.path.exists(path):
            continue
        with open(path) as fh:
            record = json.load(fh)
        meta = record.get("meta") or record.get("machine") or {}
        body = f"{make(record)}\n\n{stamp(meta, name, command)}\n"
        with open(os.path.join(out, name.replace(".json", ".md")), "w") as fh:
            fh.write(
                f"<!-- generated by experiments/render_docs.py from results/{name}: do not edit -->\n\n"
                f"**{title}**\n\n{body}"
            )
        if name == README_TABLE and os.path.exists(readme):
            _replace_between(readme, body)
        done.append(name)
    return done


def _replace_between(path: str, body: str) -> None:
    text = open(path).read()
    pattern = re.compile(re.escape(MARK[0]) + ".*?" + re.escape(MARK[1]), re.S)
    if pattern.search(text):
        with open(path, "w") as fh:
            fh.write(pattern.sub(lambda _: f"{MARK[0]}\n{body}{MARK[1]}", text))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=RESULTS, help="folder of the experiments' records (default results/)")
    args = ap.parse_args(argv)
    done = render(args.results)
    missing = sorted(set(RECORDS) - set(done))
    print(f"rendered: {', '.join(done) or 'nothing'}" + (f"; not found: {', '.join(missing)}" if missing else ""))


if __name__ == "__main__":
    main()
