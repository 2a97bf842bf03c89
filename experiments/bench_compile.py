"""Benchmark of what the default tune's programs cost before they run: tracing, lowering, compiling.

Run: python experiments/bench_compile.py [--tree NAME=DIR ...] [--repeat N]. Each case runs in
a fresh process with no compile cache, from this source tree and from every ``--tree`` given
(its packages first on ``PYTHONPATH``), the trees interleaved so that a slow spell of the
machine hits each alike. A case builds the default ``afmjax tune`` problem (4 lines a surface
there and back, the family, the envelope's corner, instrument noise) on its 8 selecting runs a
surface and takes one program through `jax.jit`'s stages, each timed: tracing to a jaxpr,
lowering to XLA, compiling, the first run, then the best of two more runs (what every later
round costs; the value printed, to tell the trees' numbers apart). The programs: the tuners' objective, and one
iteration of the smoothing gradient (9 evaluations of it in one call, what every round of
grad-ff runs). Prints a table and writes results/bench_compile.json with the machine and
versions.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from machine import machine_info, results_path, save_record, side_by_side, tree_commit

import afmjax

afmjax.configure_xla()  # its XLA options, in the record's XLA_FLAGS and every case's process

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASES = ("objective", "smoothing iteration")

# runs in the child process: one case, its stages timed, one JSON line out
_CHILD = r"""
import json, sys, time
import afmjax as aj
aj.configure_xla()
import jax, jax.numpy as jnp, numpy as np
from tuning.cli import build_parser
from tuning.cli.options import problem_from_flags
from tuning.methods import FF_START, default_start
from tuning.objective import objective
from tuning.problem import prepare, replicate
from tuning.autotune import smoothed_gradients

case = sys.argv[1]
problem = problem_from_flags(build_parser().parse_args(["tune"]))
select = replicate(prepare(problem), 8, offset=32, noise="instrument", temperature=300.0, detector_noise=1e-13)
start = default_start(problem) | FF_START
names = tuple(start)
x = jnp.log(jnp.asarray([[start[n] for n in names]], jnp.float32))
f = lambda lg: objective(select, names, jnp.exp(lg))
if case == "objective":
    program, args = jax.jit(f), (x[0],)
else:
    program = jax.jit(smoothed_gradients(f, directions=4, sigma=0.1))
    args = (x, jax.random.key_data(jax.random.key(0))[None])
t0 = time.perf_counter(); traced = program.trace(*args)
t1 = time.perf_counter(); lowered = traced.lower()
t2 = time.perf_counter(); compiled = lowered.compile()
t3 = time.perf_counter(); first = np.asarray(jax.tree.leaves(compiled(*args))[0])
t4 = time.perf_counter(); runs = []
for _ in range(2):  # the same call again: what every later round costs
    t = time.perf_counter(); again = np.asarray(jax.tree.leaves(compiled(*args))[0])
    runs.append(time.perf_counter() - t)
print(json.dumps({"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2, "first_run_s": t4 - t3,
                  "run_s": min(runs), "equations": len(traced.jaxpr.eqns), "value": first.ravel()[0].item(),
                  "same": bool(np.array_equal(first, again, equal_nan=True))}))
"""


def _case(tree: str, case: str) -> dict:
    env = os.environ | {"AFMJAX_COMPILE_CACHE": "off", "PYTHONPATH": tree}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, case], cwd=tree, env=env, check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", action="append", default=[], metavar="NAME=DIR", help="another source tree (repeatable)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each case per tree (default 2)")
    ap.add_argument("--out", default=results_path("bench_compile.json"), help="the JSON record")
    args = ap.parse_args(argv)
    trees = {"this tree": HERE} | dict(t.split("=", 1) for t in args.tree)
    commits = {name: tree_commit(tree) for name, tree in trees.items()}
    rows = []
    head = f"{'program':22s} {'tree':24s} {'trace s':>8s} {'lower s':>8s} {'compile s':>9s} {'1st run s':>9s}"
    print(f"{head} {'run s':>7s}")
    for case in CASES:
        runs = side_by_side(trees, args.repeat, lambda tree, case=case: _case(tree, case))
        for name in trees:
            stages = ("trace_s", "lower_s", "compile_s", "first_run_s", "run_s")
            best = {k: min(r[k] for r in runs[name]) for k in stages}
            median = {k: statistics.median(r[k] for r in runs[name]) for k in best}
            label = f"{name} ({commits[name]})"
            value = {"value": runs[name][0]["value"], "repeatable": all(r["same"] for r in runs[name])}
            rows.append({"program": case, "tree": label} | best | value | {"median": median, "runs": runs[name]})
            print(
                f"{case:22s} {label:24s} {best['trace_s']:8.2f} {best['lower_s']:8.2f} "
                f"{best['compile_s']:9.2f} {best['first_run_s']:9.2f} {best['run_s']:7.2f}  {value['value']!r}",
                flush=True,
            )
    save_record(
        args.out, {"meta": machine_info(), "trees": trees, "commits": commits, "repeat": args.repeat, "rows": rows}
    )
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
