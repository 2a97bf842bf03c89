"""Benchmark of the tuning workload: the closed-loop batch, sweeps, the gradient, the default tune.

Run: python experiments/bench_tuning.py [--quick] [--tune] [--big]. Each part runs in its own
process (its peak resident memory its own, and its CPU device count set before JAX starts: 1,
or one per core as the command line runs) and the table is printed and written to
results/bench_tuning.json with the machine and versions. Every time is the best of several
repeats after a compiling call (this machine is shared and noisy).

- closed: ns per trajectory-step of the tuner's tracking run (lock-in PI on `tapping`, 8 ns
  steps, 60 periods over the ramp), vmapped over Kp, at batch 1, 256 and 1024, on 1 device and
  split over the cores (`afmjax.devices.spread_vmap`);
- sweep: `tuning.sweep` in float32 (every point runs the three calibration surfaces) at a
  batch (chunk) of 1024 points, 60-period horizon, 1 device and all cores;
- cli sweep: ``afmjax sweep --grid 16 --replicas 2 --chunk 512`` at 600 and 60 periods, the
  wall difference over the step difference (compilation cancels), as shipped (the instrument's
  noise on every replica) and quiet (``--replica-noise offset``);
- gradient: the default objective (600 periods, 3 surfaces, 8 replicas) alone, and value and
  gradient by the tuner's default estimator (Gaussian smoothing, 4 directions: 9 exact
  evaluations) and by reverse mode through the smooth surrogate (20-period segments), each per
  trajectory-step of one objective;
- ``--big``: ``afmjax sweep --grid 32 --replicas 8`` at 600 periods (24576 runs);
- ``--tune``: the full default ``afmjax tune``, and the default before the tuning issue widened it
  (12 steps of 0.3, one chain), each first with an empty compile cache, then with it warm.

Every row runs twice, side by side: with the XLA options afmjax sets (`afmjax.xla_loops`: loops
compiled whole, no FMA) and with XLA's own defaults (``AFMJAX_XLA_LOOPS=off``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

REPEAT = 3


def _best(fn, repeat=REPEAT):
    import jax
    from machine import best_wall  # on the path once main has run

    jax.block_until_ready(fn())  # compile
    return best_wall(fn, repeat)


def _sweep_part(arg: str) -> dict:
    batch, devices = (int(a) for a in arg.split(":"))
    import afmjax as aj

    devices = aj.devices.use_host_cores(devices)
    import tuning

    prep = tuning.prepare(tuning.make_problem(periods=60.0, warm_periods=400.0))
    names, values = tuning.log_grid(kp=(0.1, 30.0, batch // 32), ki=(1e3, 1e6, 32))
    wall = _best(lambda: tuning.sweep(prep, names, values[:batch], chunk=batch, progress=False)[0], repeat=2)
    steps = prep.run.n_steps * 3 * batch
    return {
        "batch": batch,
        "devices": devices,
        "wall_s": wall,
        "evaluations_per_s": batch / wall,
        "ns_per_trajectory_step": wall / steps * 1e9,
    }


def _closed_part(arg: str) -> dict:
    batch, observe, devices = arg.split(":")
    import afmjax as aj

    devices = aj.devices.use_host_cores(int(devices))
    import dataclasses

    import jax
    import jax.numpy as jnp

    import tuning
    from tuning.objective import loop_sums

    batch = int(batch)
    prep = tuning.prepare(tuning.make_problem(periods=60.0, warm_periods=400.0))
    run = dataclasses.replace(prep.run, observe=observe, batched=batch > 1)
    surface = jax.tree.map(lambda a: jnp.asarray(a)[1], prep.surfaces)
    y0 = prep.initial[1]

    def one(kp):
        result = aj.simulate(prep.params, surface, run, initial=y0, control=dataclasses.replace(prep.control, kp=kp))
        return loop_sums(result, prep.params)

    kps = jnp.geomspace(1.0, 20.0, batch).astype(jnp.float32)
    f = jax.jit(aj.devices.spread_vmap(one))
    wall = _best(lambda: f(kps))
    return {
        "batch": batch,
        "observe": observe,
        "devices": devices,
        "wall_s": wall,
        "ns_per_trajectory_step": wall / (run.n_steps * batch) * 1e9,
    }


def _grad_part(arg: str) -> dict:
    import afmjax as aj

    devices = aj.devices.use_host_cores(int(arg))
    import jax
    import jax.numpy as jnp

    import tuning
    from tuning.autotune import smoothed_gradient, value_and_gradient
    from tuning.objective import combine, configure, surface_metrics

    names = ("kp", "ki", "lockin_bandwidth")
    x = jnp.log(jnp.asarray([1.0, 1e4, 2e4], jnp.float32))
    out = {"devices": devices}
    for label, mode in (("exact", "exact"), ("smooth", "smooth")):
        prep = tuning.replicate(tuning.prepare(tuning.make_problem(periods=600.0), mode=mode), 8)
        steps = prep.run.n_steps * prep.initial.shape[0]

        def loss(lg, prep=prep, truncate=None):
            params, control = configure(prep, names, jnp.exp(lg))
            return combine(surface_metrics(prep, control, params=params, truncate=truncate))

        forward = jax.jit(loss)
        out[f"forward_{label}_s"] = _best(lambda f=forward: f(x), repeat=2)
        out[f"forward_{label}_ns_per_trajectory_step"] = out[f"forward_{label}_s"] / steps * 1e9
        if mode == "exact":
            smoothed = jax.jit(smoothed_gradient(loss, directions=4, sigma=0.1))
            out["smoothing_s"] = _best(lambda f=smoothed: f(x, jax.random.key(0)), repeat=2)
            out["smoothing_ns_per_trajectory_step"] = out["smoothing_s"] / steps * 1e9
        else:
            for ad in ("reverse", "forward"):
                f = jax.jit(value_and_gradient(lambda lg, loss=loss: loss(lg, truncate=20.0), ad))
                out[f"{ad}_s"] = _best(lambda f=f: f(x), repeat=2)
                out[f"{ad}_ns_per_trajectory_step"] = out[f"{ad}_s"] / steps * 1e9
    return out


def _cli_sweep(grid: int, replicas: int, periods: float, chunk: int, extra=()) -> float:
    # no compile cache: both horizons compile their programs anew, so that compiling cancels in
    # the difference (with the cache one would load what the other compiled)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"} | {"AFMJAX_COMPILE_CACHE": "off"}
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "tuning",
                "sweep",
                "--grid",
                str(grid),
                "--replicas",
                str(replicas),
                "--periods",
                str(periods),
                "--chunk",
                str(chunk),
                "--out",
                folder,
                "--quiet",
                "--json",
                *extra,
            ],
            check=True,
            capture_output=True,
            env=env,
        )
        return time.perf_counter() - t0


def _cli_part(arg: str) -> dict:
    if arg == "big":
        wall = _cli_sweep(32, 8, 600.0, 512)
        return {"grid": 32, "replicas": 8, "periods": 600.0, "wall_s": wall}
    import afmjax as aj

    # 600 periods, not 300: with the loops compiled whole 300 - 60 periods was ~1 s, inside the
    # noise of the two runs' fixed costs (it once came out negative)
    # "small": the sweep as it ships (the instrument's noise on every replica); "quiet": offsets only
    extra = ("--replica-noise", "offset") if arg == "quiet" else ()
    walls = {p: min(_cli_sweep(16, 2, p, 512, extra) for _ in range(2)) for p in (60.0, 600.0)}
    params = aj.get_preset("tapping").params  # the CLI's default problem: 8 ns steps
    steps = {p: aj.make_run(params, dt=8e-9, periods=p, window=p).n_steps for p in walls}
    runs = 16 * 16 * 2 * 3
    d_steps = runs * (steps[600.0] - steps[60.0])
    return {
        "wall_60_s": walls[60.0],
        "wall_600_s": walls[600.0],
        "ns_per_trajectory_step": (walls[600.0] - walls[60.0]) / d_steps * 1e9,
    }


# the default afmjax tune before the tuning issue widened it: 12 steps of 0.3, one chain
TUNE_CONFIGS = {"default": [], "before": ["--steps", "12", "--learning-rate", "0.3", "--starts", "1"]}


def _tune_part(arg: str) -> dict:
    """``afmjax tune`` in configuration ``arg`` (`TUNE_CONFIGS`), twice on one new compile-cache
    folder: first with nothing compiled (as on a new machine), then with every program kept."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    out = {"config": arg, "flags": TUNE_CONFIGS[arg]}
    with tempfile.TemporaryDirectory() as cache:
        env["AFMJAX_COMPILE_CACHE"] = cache
        for label in ("cold", "warm"):
            t0 = time.perf_counter()
            done = subprocess.run(
                [sys.executable, "-m", "tuning", "tune", "--json", *TUNE_CONFIGS[arg]],
                check=True,
                capture_output=True,
                text=True,
                env=env,
            )
            out[f"{label}_s"] = time.perf_counter() - t0
            result = json.loads(done.stdout)
            out[f"{label}_ratio_to_zn"] = {r["method"]: r.get("ratio_to_zn") for r in result["results"]}
    return out


def _child(part: str, arg: str) -> None:
    parts = {"sweep": _sweep_part, "closed": _closed_part, "grad": _grad_part, "cli": _cli_part, "tune": _tune_part}
    out = parts[part](arg)
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick", action="store_true", help="the closed-loop batch and the sweep only (bench_tuning_quick.json)"
    )
    ap.add_argument("--tune", action="store_true", help="also afmjax tune: 2 setups, 2 XLA settings, cold, warm")
    ap.add_argument("--big", action="store_true", help="also the 32 x 32 x 8-replica sweep, both XLA settings (~5 min)")
    ap.add_argument("--cli-only", action="store_true", help="only the afmjax sweep row (bench_tuning_cli.json)")
    ap.add_argument("--out", default="results", help="output folder")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(*args.child)
        return
    sys.path.insert(0, os.path.dirname(__file__))
    from machine import XLA_SETTINGS, machine_info, save_record, xla_env

    def run(part, arg, xla):
        cmd = [sys.executable, __file__, "--child", part, arg]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=xla_env(xla)).stdout
        return json.loads(out.splitlines()[-1]) | {"xla": xla}

    cores = os.cpu_count() or 1
    rows = []
    print(f"{'what':52} {'XLA options':>12} {'devices':>7} {'wall s':>8} {'ns/traj-step':>13} {'peak MiB':>9}")

    def show(label, r, ns_key="ns_per_trajectory_step"):
        rows.append({"part": label} | r)
        ns = f"{r[ns_key]:13.1f}" if ns_key in r else f"{'':13}"
        print(
            f"{label:52} {r['xla']:>12} {r.get('devices', ''):>7} {r.get('wall_s', float('nan')):8.2f} {ns} "
            f"{r['peak_rss_mib']:9.0f}",
            flush=True,
        )

    def cli_rows():
        for xla in XLA_SETTINGS:
            for noise, what in (("small", "instrument noise (as shipped)"), ("quiet", "--replica-noise offset")):
                r = run("cli", noise, xla)
                label = f"afmjax sweep --grid 16 --replicas 2, {what}, 600 - 60 periods"
                show(label, r | {"wall_s": r["wall_600_s"]})

    if args.cli_only:
        cli_rows()
        path = os.path.join(args.out, "bench_tuning_cli.json")
        save_record(path, {"meta": machine_info(), "rows": rows})
        print(f"written: {path}")
        return
    for batch in (1, 256, 1024):
        for devices in (1, cores) if batch > 1 else (1,):
            for xla in XLA_SETTINGS:
                show(f"closed-loop step, batch {batch}, observe loop", run("closed", f"{batch}:loop:{devices}", xla))
    if not args.quick:
        for xla in XLA_SETTINGS:
            show("closed-loop step, batch 1, observe full", run("closed", "1:full:1", xla))
    for devices in (1, cores):
        for xla in XLA_SETTINGS:
            show("sweep step, batch 1024 (x 3 surfaces)", run("sweep", f"1024:{devices}", xla))
    if not args.quick:
        cli_rows()
        for devices, xla in ((d, x) for d in (1, cores) for x in XLA_SETTINGS):
            r = run("grad", str(devices), xla)
            for what, key in (
                ("objective, exact", "forward_exact"),
                ("objective, smooth", "forward_smooth"),
                ("value + gradient, smoothing (4 directions)", "smoothing"),
                ("value + gradient, reverse mode (smooth, 20 periods)", "reverse"),
                ("value + gradient, forward mode (smooth, 20 periods)", "forward"),
            ):
                row = {
                    "devices": devices,
                    "wall_s": r[f"{key}_s"],
                    "peak_rss_mib": r["peak_rss_mib"],
                    "xla": xla,
                    "ns_per_trajectory_step": r[f"{key}_ns_per_trajectory_step"],
                }
                show(f"{what} (600 periods x 24 runs)", row)
    if args.big:
        for xla in XLA_SETTINGS:
            r = run("cli", "big", xla)
            show("afmjax sweep --grid 32 --replicas 8, 600 periods", r | {"devices": cores})
    if args.tune:
        for config, xla in ((c, x) for c in TUNE_CONFIGS for x in XLA_SETTINGS):
            r = run("tune", config, xla)
            for label in ("cold", "warm"):
                what = "default" if config == "default" else "default before the tuning issue"
                show(f"afmjax tune ({what}), {label} compile cache", r | {"devices": cores, "wall_s": r[f"{label}_s"]})
    path = os.path.join(args.out, "bench_tuning_quick.json" if args.quick else "bench_tuning.json")
    save_record(path, {"meta": machine_info(), "rows": rows, "quick": args.quick})
    print(f"written: {path}")


if __name__ == "__main__":
    main()
