"""Run the comparison notebooks top to bottom, cell by cell, as CI does.

The notebooks are plain Python in the percent format (cells start with ``# %%``; markdown cells
with ``# %% [markdown]``): Jupyter opens them with jupytext, VS Code and Spyder run them cell by
cell, and this runner executes each in a fresh process, cell by cell in one namespace, saving
every figure a cell leaves open as ``OUT/<notebook>-<cell>-<k>.png``. Files are numbered
(``01_tuning.py`` ...) in reading order, and so that none shadows the package it imports. A failing cell stops its
notebook with the cell's number and traceback; the run exits 1 if any notebook failed.

    python experiments/notebooks/run.py [NAME ...] [--out DIR] [--timeout S]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
NOTEBOOKS = ("tuning", "robustness", "bimodal", "dynamics", "speed")  # files NN_<name>.py, in this order


def _file(name: str) -> str:
    return os.path.join(HERE, f"{NOTEBOOKS.index(name) + 1:02d}_{name}.py")


def cells(path: str) -> list[tuple[int, str, str]]:
    """(first line, kind 'code' or 'markdown', source) of each cell of a percent-format script."""
    out, kind, start, lines = [], "code", 1, []
    with open(path) as fh:
        text = fh.read().splitlines()
    for i, line in enumerate(text, start=1):
        if line.startswith("# %%"):
            if any(s.strip() for s in lines):
                out.append((start, kind, "\n".join(lines)))
            kind = "markdown" if "[markdown]" in line else "code"
            start, lines = i, []
        else:
            lines.append(line)
    if any(s.strip() for s in lines):
        out.append((start, kind, "\n".join(lines)))
    return out


def execute(path: str, out: str) -> int:
    """Run one notebook's code cells in one namespace; 0 on success, 1 at the first failing cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = os.path.splitext(os.path.basename(path))[0].split("_", 1)[-1]
    os.makedirs(out, exist_ok=True)
    namespace = {"__name__": "__main__", "__file__": path, "OUT": out}
    code_cells = [c for c in cells(path) if c[1] == "code"]
    for n, (line, _, source) in enumerate(code_cells, start=1):
        t0 = time.perf_counter()
        try:
            exec(compile(source, f"{path}:cell{n}", "exec"), namespace)
        except Exception:
            print(f"{name}: cell {n} (line {line}) failed:", file=sys.stderr)
            traceback.print_exc()
            return 1
        for k, num in enumerate(plt.get_fignums(), start=1):
            plt.figure(num).savefig(os.path.join(out, f"{name}-{n:02d}-{k}.png"), dpi=100)
        plt.close("all")
        print(f"{name}: cell {n}/{len(code_cells)} (line {line}) {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help=f"notebooks to run (default all: {', '.join(NOTEBOOKS)})")
    parser.add_argument("--out", default=os.path.join("results", "notebooks"), help="folder for the figures")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds per notebook (default 240)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one notebook in this process
    args = parser.parse_args(argv)
    if args.one:
        return execute(args.one, args.out)
    names = args.names or list(NOTEBOOKS)
    unknown = [n for n in names if n not in NOTEBOOKS]
    if unknown:
        print(f"run.py: error: unknown notebook {unknown[0]!r}: one of {', '.join(NOTEBOOKS)}", file=sys.stderr)
        return 2
    failed, rows = [], []
    for name in names:
        t0 = time.perf_counter()
        cmd = [sys.executable, os.path.abspath(__file__), "--one", _file(name), "--out", args.out]
        try:
            rc = subprocess.run(cmd, timeout=args.timeout, env=os.environ | {"MPLBACKEND": "Agg"}).returncode
        except subprocess.TimeoutExpired:
            print(f"{name}: over {args.timeout:.0f} s", file=sys.stderr)
            rc = 124
        rows.append((name, rc, time.perf_counter() - t0))
        if rc:
            failed.append(name)
    print(f"\n{'notebook':12} {'status':>8} {'wall [s]':>9}")
    for name, rc, wall in rows:
        print(f"{name:12} {'ok' if rc == 0 else f'rc {rc}':>8} {wall:9.1f}")
    print(f"figures: {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
