"""Benchmark of the tuning workload: sweep throughput against batch size, gradient evaluations,
peak memory.

Run: python experiments/bench_tuning.py [--quick]. Each part runs in its own process (so that
its peak resident memory is its own) and the table is printed and written to
results/bench_tuning.json with the machine and versions.

- sweep: gain evaluations per second of `tuning.sweep` in float32 (every point runs the three
  calibration surfaces), at batch (chunk) sizes 64 to 4096, on a 60-period horizon (a tenth of
  the default problem's; evaluations per second scale inversely with the horizon);
- gradient: value-and-gradient evaluations per second of the autotuner's smooth objective on the
  default problem (600 periods, 3 surfaces), and its peak memory.
The full default `afmjax tune` is timed by running it (`--tune`, a few minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _sweep_part(batch: int) -> dict:
    import tuning

    prep = tuning.prepare(tuning.make_problem(periods=60.0, warm_periods=400.0))
    names, values = tuning.log_grid(kp=(0.1, 30.0, batch // 32), ki=(1e3, 1e6, 32))
    tuning.sweep(prep, names, values[:batch], chunk=batch, progress=False)  # compile
    t0 = time.perf_counter()
    tuning.sweep(prep, names, values[:batch], chunk=batch, progress=False)
    wall = time.perf_counter() - t0
    steps = prep.run.n_steps * 3 * batch
    return {
        "batch": batch,
        "wall_s": wall,
        "evaluations_per_s": batch / wall,
        "ns_per_trajectory_step": wall / steps * 1e9,
    }


def _closed_part(arg: str) -> dict:
    """ns per trajectory-step of the tuner's tracking run (lock-in PI on `tapping`, 8 ns steps,
    60 periods over the ramp), vmapped over Kp at ``batch``, with the run's ``observe`` mode."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    import afmjax as aj
    import tuning
    from tuning.objective import loop_sums

    batch, observe = arg.split(":")
    batch = int(batch)
    prep = tuning.prepare(tuning.make_problem(periods=60.0, warm_periods=400.0))
    run = dataclasses.replace(prep.run, observe=observe)
    surface = jax.tree.map(lambda a: jnp.asarray(a)[1], prep.surfaces)
    y0 = prep.initial[1]

    def one(kp):
        result = aj.simulate(prep.params, surface, run, initial=y0, control=dataclasses.replace(prep.control, kp=kp))
        return loop_sums(result, prep.params)

    kps = jnp.geomspace(1.0, 20.0, batch).astype(jnp.float32)
    f = jax.jit(jax.vmap(one))
    jax.block_until_ready(f(kps))
    t0 = time.perf_counter()
    jax.block_until_ready(f(kps))
    wall = time.perf_counter() - t0
    return {
        "batch": batch,
        "observe": observe,
        "wall_s": wall,
        "ns_per_trajectory_step": wall / (run.n_steps * batch) * 1e9,
    }


def _grad_part() -> dict:
    import jax
    import jax.numpy as jnp

    import tuning
    from tuning.objective import objective

    prep = tuning.prepare(tuning.make_problem(), mode="smooth")
    f = jax.jit(jax.value_and_grad(lambda lg: objective(prep, ("kp", "ki"), jnp.exp(lg))))
    x = jnp.log(jnp.asarray([3.0, 2e4], jnp.float32))
    jax.block_until_ready(f(x))
    t0 = time.perf_counter()
    n = 3
    for i in range(n):
        jax.block_until_ready(f(x + 0.01 * i))
    wall = (time.perf_counter() - t0) / n
    return {"wall_s_per_gradient": wall, "gradients_per_s": 1.0 / wall, "steps": prep.run.n_steps * 3}


def _tune_part() -> dict:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tuning", "tune", "--json"], check=True, capture_output=True)
    return {"afmjax_tune_default_s": time.perf_counter() - t0}


def _child(part: str, arg: str) -> None:
    out = {"sweep": lambda: _sweep_part(int(arg)), "closed": lambda: _closed_part(arg), "grad": _grad_part,
           "tune": _tune_part}[part]()  # fmt: skip
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="batches 64 and 256 only")
    ap.add_argument("--tune", action="store_true", help="also time the full default afmjax tune")
    ap.add_argument("--out", default="results", help="output folder")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(*args.child)
        return

    def run(part, arg=""):
        cmd = [sys.executable, __file__, "--child", part, arg or "-"]
        return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])

    batches = (64, 256) if args.quick else (64, 256, 1024, 4096)
    rows = []
    print(f"{'part':24} {'wall s':>8} {'per second':>12} {'ns/traj-step':>13} {'peak MiB':>9}")
    for b in batches:
        r = run("sweep", str(b))
        rows.append({"part": f"sweep batch {b}"} | r)
        print(f"{'sweep batch ' + str(b):24} {r['wall_s']:8.2f} {r['evaluations_per_s']:12.2f} "
              f"{r['ns_per_trajectory_step']:13.1f} {r['peak_rss_mib']:9.0f}")  # fmt: skip
    print(f"{'closed-loop step':24} {'batch':>8} {'observe':>12} {'ns/traj-step':>13} {'peak MiB':>9}")
    for b in (1, 256) if args.quick else (1, 256, 1024):
        for observe in ("full", "loop"):
            r = run("closed", f"{b}:{observe}")
            rows.append({"part": f"closed-loop step batch {b} observe {observe}"} | r)
            print(f"{'closed-loop step':24} {b:8d} {observe:>12} {r['ns_per_trajectory_step']:13.1f} "
                  f"{r['peak_rss_mib']:9.0f}")  # fmt: skip
    r = run("grad")
    rows.append({"part": "gradient"} | r)
    print(f"{'gradient (600 periods)':24} {r['wall_s_per_gradient']:8.2f} {r['gradients_per_s']:12.3f} "
          f"{r['wall_s_per_gradient'] / r['steps'] * 1e9:13.1f} {r['peak_rss_mib']:9.0f}")  # fmt: skip
    if args.tune:
        r = run("tune")
        rows.append({"part": "afmjax tune (default)"} | r)
        print(f"{'afmjax tune (default)':24} {r['afmjax_tune_default_s']:8.1f}")
    from machine import machine_info

    meta = machine_info()
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench_tuning.json"), "w") as fh:
        json.dump({"meta": meta, "rows": rows}, fh, indent=2)
    print(f"written: {args.out}/bench_tuning.json")


if __name__ == "__main__":
    main()
