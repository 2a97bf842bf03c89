"""Benchmark: a batch of trajectories padded to whole vector lanes, against the batch as it is.

Run: python experiments/bench_lanes.py [--periods 30] [--repeat 5]. Prints a table and writes
results/bench_lanes.json with the machine and versions. XLA's CPU backend vectorises a batched
step over the batch's trailing axis, 8 float32 trajectories a vector under afmjax's AVX cap
(`afmjax.devices.lanes`). Side by side in one process, on one CPU device, the tuner's single
scan with the instrument's noise (`tapping` at 8 ns, the default problem's three surfaces, the
runs' own noise streams) for batches of runs just below, at and above whole vectors: vmapped as
it is (``jax.vmap``) and padded to whole vectors (`afmjax.devices.lane_vmap`, what afmjax runs),
in us per step of the whole batch and ns per trajectory-step, with whether the padded batch's
numbers are the plain batch's bit for bit. The second block is the smoothing tuner's shape:
9 loops with their gains batched, each on the runs (the runs the inner, vector axis).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

ONE_LOOP = (96, 100, 104, 105, 106, 108, 112)
PROBES, PROBE_RUNS = 9, (12, 16, 36, 40)


def _best(fn, repeat):
    from machine import best_wall  # on the path once main has run

    return best_wall(fn, repeat)


def _cases(periods: float):
    """(label, probes, runs, plain fn, padded fn, argument) per case."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tuning.problem import make_problem, prepare, replicate

    most = max(ONE_LOOP + PROBE_RUNS)
    base = replicate(prepare(make_problem(lines=1, periods=periods)), -(-most // 3), noise="instrument")
    control = dataclasses.replace(base.control, kp=10.4, ki=1.08e5)
    keys = jnp.asarray(base.keys)

    def runs_of(n):
        take = np.arange(n)
        return jax.tree.map(lambda a: a[take], base.surfaces), base.initial[take], keys[take]

    def one(kp, surface, y0, key):
        r = afmjax.simulate(
            base.params, surface, base.run, initial=y0, control=dataclasses.replace(control, kp=kp), key=key
        )
        return r.trace.estimate

    for probes, sizes in ((1, ONE_LOOP), (PROBES, PROBE_RUNS)):
        for n in sizes:
            args = runs_of(n)
            made = {}
            for name, vm in (("plain", jax.vmap), ("padded", afmjax.devices.lane_vmap)):

                def loop(kp, vm=vm, args=args):
                    return vm(lambda s, y0, k: one(kp, s, y0, k))(*args)

                made[name] = jax.jit(loop if probes == 1 else jax.vmap(loop))
            kp = jnp.float32(10.4) if probes == 1 else jnp.linspace(5.0, 12.0, probes, dtype=jnp.float32)
            label = "one loop" if probes == 1 else f"{probes} loops batched"
            yield label, probes, n, made["plain"], made["padded"], kp, base.run.n_steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=float, default=30.0, help="periods of each scan (default 30)")
    ap.add_argument("--repeat", type=int, default=5, help="rounds of timed calls, the best kept (default 5)")
    ap.add_argument("--out", default=None, help="the record's path (default results/bench_lanes.json)")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(__file__))
    import jax
    import numpy as np
    from machine import machine_info, results_path, save_record

    rows, calls = [], []
    for label, probes, n, plain, padded, kp, steps in _cases(args.periods):
        a, b = (np.asarray(jax.block_until_ready(f(kp))) for f in (plain, padded))
        width = afmjax.devices.lanes(np.float32)
        rows.append(
            dict(
                shape=label,
                runs=n,
                padded_to=afmjax.devices._lane_multiple(n, width),
                steps=steps,
                probes=probes,
                identical=bool(np.array_equal(a, b, equal_nan=True)),
                plain_s=float("inf"),
                padded_s=float("inf"),
            )
        )
        calls.append((lambda f=plain, kp=kp: f(kp), lambda f=padded, kp=kp: f(kp)))
        print(f"  compiled: {label}, {n} runs", file=sys.stderr, flush=True)
    for _ in range(args.repeat):  # interleaved: a slow spell of a shared machine falls on every case
        for row, (plain, padded) in zip(rows, calls, strict=True):
            row["plain_s"] = min(row["plain_s"], _best(plain, 1))
            row["padded_s"] = min(row["padded_s"], _best(padded, 1))
    for r in rows:
        for k in ("plain", "padded"):
            r[f"{k}_us_per_step"] = r[f"{k}_s"] / r["steps"] * 1e6
            r[f"{k}_ns_per_trajectory_step"] = r[f"{k}_s"] / (r["steps"] * r["runs"] * r["probes"]) * 1e9
        r["speedup"] = r["plain_s"] / r["padded_s"]
    print(
        f"{'shape':18} {'runs':>5} {'padded':>6} {'plain us/step':>13} {'padded us/step':>14} {'speedup':>7} identical"
    )
    for r in rows:
        print(
            f"{r['shape']:18} {r['runs']:5d} {r['padded_to']:6d} {r['plain_us_per_step']:13.3f} "
            f"{r['padded_us_per_step']:14.3f} {r['speedup']:7.2f} {r['identical']}"
        )
    path = args.out or results_path("bench_lanes.json")
    save_record(path, {"meta": machine_info(), "settings": vars(args), "rows": rows})
    print(f"written: {path}")


if __name__ == "__main__":
    main()
