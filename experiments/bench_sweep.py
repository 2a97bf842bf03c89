"""Benchmark: a gain sweep's two layouts, each point's replicas inside a vmap over the points or the
points inside every run, side by side.

Run: python experiments/bench_sweep.py [--periods 100] [--points 64] [--repeat 3]. Prints a table
and writes results/bench_sweep.json with the machine and versions. On one CPU device, the default
tuning problem's single scan (`tapping`, lock-in PI, 8 ns steps, the three calibration surfaces),
``--points`` Kp x Ki points, with 1, 2 and 8 replicas a surface, quiet (offsets only) and with the
instrument's noise; each case in two programs:

- points outside: ``vmap`` over the points of `tuning.surface_metrics` (``by_surface=True``), which
  vmaps each surface's replicas itself (the sweep's evaluator before 2026-12-25): a step's arrays
  are (points, replicas);
- points inside: `tuning.objective.points_metrics`, the replicas the outer vmap and the points the
  inner one (the sweep's evaluator now): a step's arrays are (replicas, points).

Each compiled first, then timed in ``--repeat`` interleaved rounds, the best kept; ns per
trajectory-step, the ratio, and whether the two give the same numbers bit for bit.
"""

from __future__ import annotations

import argparse
import sys
import time

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation


def _cases(periods: float, points: int):
    import jax
    import numpy as np

    from tuning.objective import points_metrics, surface_metrics, with_gains
    from tuning.problem import make_problem, prepare, replicate
    from tuning.sweep import log_grid

    base = prepare(make_problem(periods=periods))
    side = int(round(np.sqrt(points)))
    names, values = log_grid(kp=(0.1, 30.0, side), ki=(1e3, 1e6, points // side))
    values = np.asarray(values, dtype=np.float32)
    for replicas in (1, 2, 8):
        for noise in ("offset", "instrument"):
            if replicas == 1 and noise == "instrument":
                continue  # one run a surface is the unperturbed run
            prep = base if replicas == 1 else replicate(base, replicas, noise=noise)

            def outside(vs, prep=prep):
                one = lambda v: surface_metrics(prep, with_gains(prep.control, names, v), by_surface=True)  # noqa: E731
                return jax.vmap(one)(vs)

            def inside(vs, prep=prep):
                return points_metrics(prep, names, vs)

            runs = prep.initial.shape[0] * values.shape[0]
            label = f"{replicas} replica{'s' if replicas > 1 else ''} a surface" + (
                f", {noise}" if replicas > 1 else ""
            )
            yield label, jax.jit(outside), jax.jit(inside), values, runs * prep.run.n_steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=float, default=100.0, help="periods of each scan (default 100)")
    ap.add_argument("--points", type=int, default=64, help="gain points (default 64)")
    ap.add_argument("--repeat", type=int, default=3, help="timed rounds, the best kept (default 3)")
    ap.add_argument("--out", default=None, help="the record's path (default results/bench_sweep.json)")
    args = ap.parse_args(argv)
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    import jax
    import numpy as np
    from machine import best_wall, machine_info, results_path, save_record

    rows, calls = [], []
    for label, outside, inside, values, steps in _cases(args.periods, args.points):
        t0 = time.perf_counter()
        a = np.asarray(jax.block_until_ready(outside(values)))
        b = np.asarray(jax.block_until_ready(inside(values)))
        print(f"  compiled: {label} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
        rows.append(dict(case=label, trajectory_steps=steps, identical=bool(np.array_equal(a, b))))
        calls.append((outside, inside, values))
    walls = [[float("inf"), float("inf")] for _ in rows]
    for _ in range(args.repeat):
        for w, (outside, inside, values) in zip(walls, calls, strict=True):
            w[0] = min(w[0], best_wall(lambda f=outside, v=values: f(v), 1))
            w[1] = min(w[1], best_wall(lambda f=inside, v=values: f(v), 1))
    print(f"{'case':36} {'outside ns':>11} {'inside ns':>10} {'speedup':>8} {'identical':>9}")
    for r, w in zip(rows, walls, strict=True):
        r["outside_ns_per_trajectory_step"] = w[0] / r["trajectory_steps"] * 1e9
        r["inside_ns_per_trajectory_step"] = w[1] / r["trajectory_steps"] * 1e9
        r["speedup"] = w[0] / w[1]
        print(
            f"{r['case']:36} {r['outside_ns_per_trajectory_step']:11.1f} {r['inside_ns_per_trajectory_step']:10.1f} "
            f"{r['speedup']:8.2f} {str(r['identical']):>9}"
        )
    path = args.out or results_path("bench_sweep.json")
    save_record(path, {"meta": machine_info(), "settings": vars(args), "rows": rows})
    print(f"written: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
