"""Benchmark of the ``afmjax`` console script: whole commands, wall time from process start to exit.

Run: python experiments/bench_cli.py [--tree NAME=DIR ...] [--repeat N] [--default-tune]. Each command of
`COMMANDS` runs as ``python -m tuning.cli ...`` in a fresh process with no compile cache, so
that every run compiles what it needs (the work a new user's first run does). With ``--tree``,
the same commands run from other source trees too (their packages first on ``PYTHONPATH``),
interleaved with this one's, so that two versions of the code are compared side by side in one
run on one machine. Prints a table and writes results/bench_cli.json with the machine and
versions. ``--default-tune`` times the default ``afmjax tune`` instead, twice per tree in a row on
one compile cache of its own: first with the cache empty (cold), then with what the first run
left in it (warm); grad-ff's judged ratios are recorded beside the times, so that trees whose
numbers differ are seen to (results/bench_cli_tune.json); with ``--compile-log`` also what JAX's
compile log counts in each run: programs compiled, cache hits, seconds compiling, tracing and
lowering (results/bench_cli_tune_log.json).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

from machine import machine_info, results_path, save_record, side_by_side, tree_commit

import afmjax

# afmjax's XLA options in this process's XLA_FLAGS, which the record's stamp reads and every
# command inherits (the console script would set the same ones itself)
afmjax.configure_xla()

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# (label, arguments): the quick start's closed-loop run, its short tune and its sweep
COMMANDS = (
    ("simulate, PI loop, 100 periods", ["simulate", "--controller", "pi", "--ki", "2e4", "--periods", "100", "--json"]),
    (
        "tune, 100 periods, zn + grad (2 steps)",
        ["tune", "--periods", "100", "--replicas", "2", "--methods", "zn,grad", "--steps", "2", "--json"],
    ),
    ("sweep, 4 x 4 grid, 60 periods", ["sweep", "--grid", "4", "--periods", "60", "--json"]),
)


def _time(tree: str, args: list[str]) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        argv = list(args) + (["--out", os.path.join(tmp, "out")] if args[0] == "sweep" else [])
        env = os.environ | {"AFMJAX_COMPILE_CACHE": "off", "PYTHONPATH": tree, "MPLBACKEND": "Agg"}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "tuning.cli", *argv, "--quiet"], cwd=tmp, env=env, check=True, capture_output=True
        )
        return time.perf_counter() - t0


def compile_log(text: str) -> dict:
    """What JAX's compile log (``JAX_LOG_COMPILES=1``) says a process did: programs compiled and
    the seconds, persistent-cache hits, and the seconds tracing and lowering."""

    def seconds(pattern):
        return [float(v) for v in re.findall(pattern + r" in ([0-9.eE+-]+) sec", text)]

    compiled = seconds(r"Finished XLA compilation of \S+")
    return {
        "compiles": len(compiled),
        "compile_s": sum(compiled),
        "cache_hits": len(re.findall(r"[Pp]ersistent compilation cache hit", text)),
        "trace_s": sum(seconds(r"Finished tracing (?:\+ transforming )?\S+ for \S+")),
        "lower_s": sum(seconds(r"Finished jaxpr to MLIR module conversion \S+")),
    }


def _tune_cold_warm(tree: str, log: bool = False) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = os.environ | {"AFMJAX_COMPILE_CACHE": os.path.join(tmp, "cache"), "PYTHONPATH": tree, "MPLBACKEND": "Agg"}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        if log:
            env["JAX_LOG_COMPILES"] = "1"
        for run in ("cold", "warm"):
            folder = os.path.join(tmp, run)
            t0 = time.perf_counter()
            argv = [sys.executable, "-m", "tuning.cli", "tune", "--out", folder, "--quiet"]
            done = subprocess.run(argv, cwd=tmp, env=env, check=True, capture_output=True, text=True)
            out[f"{run}_s"] = time.perf_counter() - t0
            if log:
                out[f"{run}_log"] = compile_log(done.stderr)
            with open(os.path.join(folder, "results.json")) as fh:
                entry = next(e for e in json.load(fh)["results"] if e["method"] == "grad-ff")
            out[f"{run}_grad_ff"] = [entry["ratio_to_zn"], entry["held_out"]["ratio_to_zn"]]
    return out


def _default_tune(trees, commits, repeat, path, log=False):
    runs = side_by_side(trees, repeat, lambda tree: _tune_cold_warm(tree, log))
    rows = []
    for name in trees:
        cold, warm = ([r[f"{k}_s"] for r in runs[name]] for k in ("cold", "warm"))
        ratios = runs[name][0]["cold_grad_ff"]
        rows.append(
            {"command": "afmjax tune (the default)", "tree": f"{name} ({commits[name]})", "cold_s": min(cold)}
            | {"warm_s": min(warm), "grad_ff_x_zn": ratios[0], "held_out_x_zn": ratios[1], "runs": runs[name]}
        )
        if log:  # the first run's compile logs
            first = runs[name][0]
            for k in ("cold", "warm"):
                rows[-1] |= {f"{k}_{key}": value for key, value in first[f"{k}_log"].items()}
        print(f"{name:14s} cold {min(cold):7.1f} s  warm {min(warm):7.1f} s  grad-ff x ZN-PI {ratios}", flush=True)
    save_record(path, {"meta": machine_info(), "trees": trees, "commits": commits, "repeat": repeat, "rows": rows})
    print(f"written: {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--tree",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="another source tree to time beside this one (repeatable)",
    )
    ap.add_argument("--repeat", type=int, default=3, help="runs of each command per tree (default 3)")
    ap.add_argument(
        "--out", default=None, help="the JSON record (default results/bench_cli.json or bench_cli_tune.json)"
    )
    ap.add_argument("--default-tune", action="store_true", help="the default afmjax tune, cold then warm, instead")
    ap.add_argument(
        "--compile-log",
        action="store_true",
        help="with --default-tune: JAX's compile log on, its counts and seconds recorded (the logging costs a little)",
    )
    args = ap.parse_args(argv)
    trees = {"this tree": HERE} | dict(t.split("=", 1) for t in args.tree)
    commits = {name: tree_commit(tree) for name, tree in trees.items()}
    if args.default_tune:
        path = args.out or results_path("bench_cli_tune_log.json" if args.compile_log else "bench_cli_tune.json")
        return _default_tune(trees, commits, args.repeat, path, log=args.compile_log)
    rows = []
    for label, command in COMMANDS:
        walls = side_by_side(trees, args.repeat, lambda tree, command=command: _time(tree, command))
        for name in trees:
            rows.append(
                {
                    "command": label,
                    "argv": command,
                    "tree": f"{name} ({commits[name]})",
                    "walls_s": walls[name],
                    "best_s": min(walls[name]),
                    "median_s": statistics.median(walls[name]),
                }
            )
            print(
                f"{label:42s} {name:14s} best {min(walls[name]):6.2f} s  median "
                f"{statistics.median(walls[name]):6.2f} s",
                flush=True,
            )
    save_record(
        args.out or results_path("bench_cli.json"),
        {"meta": machine_info(), "trees": trees, "commits": commits, "repeat": args.repeat, "rows": rows},
    )
    print(f"written: {args.out or results_path('bench_cli.json')}")


if __name__ == "__main__":
    main()
