"""Benchmark: what one closed-loop step costs on the tuner's runs, and what its noise costs.

Run: python experiments/bench_step.py [--periods 100] [--replicas 36] [--repeat 5]. Prints a
table and writes results/bench_step.json with the machine and versions. Side by side in one
process, on one CPU device, the same batch (the default tuning problem's three surfaces x
``--replicas``, `tapping` at 8 ns steps, observed as the tuner reads it), in two shapes: one
loop on every run (the judge's, a sweep point's), and the smoothing tuner's round, 9 loops at
once with their gains batched, on 8 replicas per surface:

- the plain single scan: one line from the engaged state, no feedforward, no noise;
- the same with the instrument's noise (thermal force, detector);
- the lines in order (4 lines, trace and retrace, the state carried), with feedforward, quiet;
- the lines in order with feedforward and the instrument's noise: what the default tune runs;

each in ns per trajectory-step (compiled first, then ``--repeat`` rounds of one call per case,
interleaved, the best kept) and as a ratio to the plain single scan, with the seconds spent tracing and compiling each
(`afmjax.compiles`). Then the noise's generation alone, per normal draw at the width a record
needs: `jax.random.normal` against `afmjax.noise.draws` (the generator the steps use).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation


def _best(fn, repeat):
    from machine import best_wall  # on the path once main has run

    return best_wall(fn, repeat)


CASES = (
    ("single scan, quiet", 1, "offset"),
    ("single scan, instrument noise", 1, "instrument"),
    ("4 lines in order + feedforward, quiet", 4, "offset"),
    ("4 lines in order + feedforward, instrument noise", 4, "instrument"),
)
PROBES = 9  # the smoothing tuner's candidates per round (2 x 4 directions + the point)


def _cases(periods: float, replicas: int, probes: int):
    """(label, objective of Kp, Kp, trajectories, steps per trajectory) per case: one loop on
    every run (the judge's and a sweep point's shape), then ``probes`` loops at once with their
    gains batched (the smoothing tuner's round, on 8 replicas per surface)."""
    import jax
    import jax.numpy as jnp

    from tuning.objective import surface_metrics
    from tuning.problem import make_problem, prepare, replicate

    for shape, reps, n in (("one loop", replicas, 1), (f"{probes} loops batched", 8, probes)):
        for label, lines, noise in CASES:
            prep = replicate(prepare(make_problem(lines=lines, periods=periods)), reps, noise=noise)
            control = dataclasses.replace(prep.control, kp=10.4, ki=1.08e5)
            if lines > 1:  # a learned profile that moves: the feedforward path is taken in full
                control = dataclasses.replace(control, ff_gain=0.5, ff_lead=30e-6, ff_bandwidth=8e3)

            def one(kp, prep=prep, control=control):
                return surface_metrics(prep, dataclasses.replace(control, kp=kp))

            fn = jax.jit(one) if n == 1 else jax.jit(jax.vmap(one))
            kp = jnp.float32(10.4) if n == 1 else jnp.linspace(5.0, 12.0, n, dtype=jnp.float32)
            scans = 2 * lines if lines > 1 else 1
            yield f"{label} ({shape})", fn, kp, n * prep.initial.shape[0], prep.run.n_steps * scans


def _step_rows(periods, replicas, probes, repeat):
    """Every case compiled first, then timed in ``repeat`` rounds of one call each, the cases
    interleaved, the best kept: a shared machine's slow spells then fall on every case alike."""
    import jax

    rows, calls = [], []
    for label, fn, kp, batch, steps in _cases(periods, replicas, probes):
        with afmjax.compiles.counting() as c:
            t0 = time.perf_counter()
            jax.block_until_ready(fn(kp))
            first = time.perf_counter() - t0
        calls.append(lambda fn=fn, kp=kp: fn(kp))
        rows.append(
            dict(
                what=label,
                batch=batch,
                steps_per_trajectory=steps,
                first_call_s=first,
                compiles=c.compiles,
                compile_s=c.compile_s,
                trace_s=c.trace_s,
                wall_s=float("inf"),
            )
        )
        print(f"  compiled: {label} ({c.compile_s:.1f} s)", file=sys.stderr, flush=True)
    for _ in range(repeat):
        for row, call in zip(rows, calls, strict=True):
            row["wall_s"] = min(row["wall_s"], _best(call, 1))
    for r in rows:
        r["ns_per_trajectory_step"] = r["wall_s"] / (r["batch"] * r["steps_per_trajectory"]) * 1e9
    for i, r in enumerate(rows):  # to each shape's own plain single scan
        r["x_plain"] = r["ns_per_trajectory_step"] / rows[i - i % len(CASES)]["ns_per_trajectory_step"]
    return rows


def _noise_rows(replicas, repeat):
    """Generation alone, per normal: a record's draws (64 per channel, three channels) for 171
    records of each of 3 x ``replicas`` trajectories, inside a scan over the records as the
    steps draw them."""
    import jax
    import jax.numpy as jnp

    from afmjax import noise

    batch, records, per = 3 * replicas, 171, 64
    ids = noise.channels(1, True, True)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(batch))

    def over_records(draw):
        def one(k):
            def body(acc, r):
                return acc + sum(jnp.sum(a) for a in draw(k, r)), None

            return jax.lax.scan(body, jnp.zeros(()), jnp.arange(records))[0]

        return jax.jit(jax.vmap(one))

    def by_jax(k, r):
        return (jax.random.normal(jax.random.fold_in(k, r), (per, len(ids))),)

    def by_afmjax(k, r):
        return noise.draws(k, r * per, per, ids, jnp.float32)

    rows = []
    n = batch * records * per * len(ids)
    for label, draw in (("jax.random.normal", by_jax), ("afmjax.noise.draws", by_afmjax)):
        fn = over_records(draw)
        jax.block_until_ready(fn(keys))
        wall = _best(lambda fn=fn: fn(keys), repeat)
        rows.append(dict(what=f"noise generation: {label}", batch=batch, wall_s=wall, ns_per_normal=wall / n * 1e9))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=float, default=100.0, help="periods of each scan (default 100)")
    ap.add_argument("--replicas", type=int, default=36, help="replicas per surface (default 36: a batch of 108)")
    ap.add_argument("--repeat", type=int, default=5, help="rounds of timed calls, the best kept (default 5)")
    ap.add_argument("--out", default=None, help="the record's path (default results/bench_step.json)")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.dirname(__file__))
    from machine import machine_info, results_path, save_record

    steps = _step_rows(args.periods, args.replicas, PROBES, args.repeat)
    gen = _noise_rows(args.replicas, args.repeat)
    print(f"{'what':66} {'batch':>6} {'ns/traj-step':>13} {'x plain':>8} {'compiles':>8} {'compile s':>9}")
    for r in steps:
        print(
            f"{r['what']:66} {r['batch']:6d} {r['ns_per_trajectory_step']:13.1f} {r['x_plain']:8.2f} "
            f"{r['compiles']:8d} {r['compile_s']:9.1f}"
        )
    for r in gen:
        print(f"{r['what']:66} {r['batch']:6d} {r['ns_per_normal']:10.2f} ns per normal")
    path = args.out or results_path("bench_step.json")
    save_record(path, {"meta": machine_info(), "settings": vars(args), "steps": steps, "noise": gen})
    print(f"written: {path}")


if __name__ == "__main__":
    main()
