"""Benchmark: ns per step of afmjax against a compiled scalar loop and an event-driven solver.

Run: python experiments/bench_simulate.py [--quick]. Prints a table and writes
results/bench_simulate.json with the machine and versions. Needs the `bench` extra (numba,
scipy). The trajectory is thesis-single (Table 4.1, 100 kHz drive, 6 nm flat sample, b = 45 nm,
from rest): clean impacts at 0.03-0.05 m/s, so accuracy is measured on the first 8 impact
times against a tight-tolerance SciPy solution (rtol 1e-12), not on the irregular late orbit.
Every afmjax row runs twice, side by side: with the XLA options afmjax sets (`afmjax.xla_loops`)
and with XLA's own defaults (``AFMJAX_XLA_LOOPS=off``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))


def _timeit(fn, repeat=3):
    fn()  # compile / warm up
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _constants():
    import reference as ref

    import afmjax as aj

    p = aj.get_preset("thesis-single").params
    return p, ref.constants_from(p, 6e-9)


def _numba_loop():
    """The same scheme (kick-drift, closed-form damping, located crossing with the mid-step
    velocity correction, DMT) as a plain compiled scalar loop with lock-in sums."""
    import numba

    @numba.njit(cache=False, fastmath=False)
    def run(n_steps, dt, w2, g, m, F, wd, hr6, a0, crep, r, base, out_t):
        z = 0.0
        v = 0.0
        kick = 1.0 / (1.0 + 0.5 * g * dt)
        c, s = 1.0, 0.0
        omc = 2.0 * math.sin(0.5 * wd * dt) ** 2
        sn = math.sin(wd * dt)
        xs = 0.0
        xc = 0.0
        hits = 0
        for n in range(n_steps):
            l = base + z
            if l > a0:
                f = -hr6 / (l * l)
            else:
                d = a0 - l
                f = -hr6 / (a0 * a0) + crep * d * math.sqrt(d)
            a = (-w2 * z + (F * s + f) / m - g * v) * kick
            v += dt * a
            zn = z + dt * v
            ln = base + zn
            if l >= 0.0 and ln < 0.0:
                th = l / (l - ln)
                u = v + a * (th - 0.5) * dt
                sp = max(-u, 0.0)
                re = 0.0 if 2.0 * r * sp < max(-a, 0.0) * dt else r
                dv = (1.0 + re) * sp
                v += dv
                zn += (1.0 - th) * dt * dv
                if re > 0.0 and hits < out_t.shape[0]:
                    out_t[hits] = (n + th) * dt
                    hits += 1
            xs += z * s
            xc += z * c
            z = zn
            c2 = c - (c * omc + s * sn)
            s2 = s - (s * omc - c * sn)
            nrm = 1.5 - 0.5 * (c2 * c2 + s2 * s2)
            c, s = c2 * nrm, s2 * nrm
        return z, xs, xc, hits

    return run


def _impact_error(times_us, T_ref):
    n = min(8, len(times_us))
    return float(np.max(np.abs(np.asarray(times_us[:n]) - T_ref[:n])))


def _afmjax_rows(x64, batch, quick, T_ref, cores=False):
    """afmjax timings in this process. float32 runs with jax_enable_x64 off: with it on, XLA's
    CPU runtime splits the step loop into concurrently dispatched kernels (measured ~10x
    slower), so each precision is measured in its own process. ``cores``: only the batch, split
    over one CPU device per core (`afmjax.devices`)."""
    import afmjax as aj

    devices = aj.devices.use_host_cores() if cores else 1
    import jax

    jax.config.update("jax_enable_x64", x64)
    import dataclasses

    import jax.numpy as jnp

    p, _ = _constants()
    periods = 10
    rows = []
    if not cores:
        run = aj.make_run(p, dt=1e-9, periods=periods, window=5, x64=x64)
        sim = jax.jit(lambda q, run=run: aj.simulate(q, aj.flat(6e-9), run))
        wall = _timeit(lambda: jax.block_until_ready(sim(p)))
        t_us, _ = aj.impact_list(sim(p), run)
        rows.append(
            dict(
                method=f"afmjax single ({'f64' if x64 else 'f32'})",
                ns_per_step=wall / run.n_steps * 1e9,
                impact_time_error_us=_impact_error(t_us * 1e6, T_ref),
                wall_s=wall,
            )
        )
    brun = aj.make_run(p, dt=1e-9, periods=2 if quick else periods, window=1, x64=x64, chunk=64, batched=True)
    bases = jnp.linspace(40e-9, 50e-9, batch)
    bsim = jax.jit(
        aj.devices.spread_vmap(
            lambda b, brun=brun: aj.tone_lockin(aj.simulate(dataclasses.replace(p, base=b), aj.flat(6e-9), brun), p)[0]
        )
    )
    bwall = _timeit(lambda: jax.block_until_ready(bsim(bases)))
    on = f", {devices} devices" if cores else ""
    rows.append(
        dict(
            method=f"afmjax vmap batch {batch} ({'f64' if x64 else 'f32'}{on})",
            ns_per_step=bwall / brun.n_steps / batch * 1e9,
            impact_time_error_us=None,
            wall_s=bwall,
        )
    )
    if not cores:  # the same batch with the thermal force at 300 K (a key per trajectory)
        hot = dataclasses.replace(p, temperature=300.0)
        hrun = dataclasses.replace(brun, noise=("thermal",))
        keys = jax.random.split(jax.random.key(0), batch)
        hsim = jax.jit(
            jax.vmap(
                lambda b, k, hrun=hrun: aj.tone_lockin(
                    aj.simulate(dataclasses.replace(hot, base=b), aj.flat(6e-9), hrun, key=k), p
                )[0]
            )
        )
        hwall = _timeit(lambda: jax.block_until_ready(hsim(bases, keys)))
        rows.append(
            dict(
                method=f"afmjax vmap batch {batch} + thermal 300 K ({'f64' if x64 else 'f32'})",
                ns_per_step=hwall / brun.n_steps / batch * 1e9,
                impact_time_error_us=None,
                wall_s=hwall,
            )
        )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="smaller batch and fewer steps (smoke run)")
    ap.add_argument("--part", choices=["f32", "f64", "f32-cores"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    import subprocess

    import reference as ref
    from machine import XLA_SETTINGS, xla_env

    _, c = _constants()
    batch = 64 if args.quick else 1024
    T_ref, _, _ = ref.solve(c, 40.0, rtol=1e-12, atol=1e-12)
    if args.part:
        rows = _afmjax_rows(args.part == "f64", batch, args.quick, T_ref, cores=args.part == "f32-cores")
        print(json.dumps(rows))
        return
    rows = []
    for part in ("f32", "f32-cores", "f64"):
        for xla in XLA_SETTINGS:
            cmd = [sys.executable, __file__, "--part", part] + (["--quick"] if args.quick else [])
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=xla_env(xla)).stdout
            rows += [r | {"xla": xla} for r in json.loads(out.strip().splitlines()[-1])]
    impact_error = lambda t: _impact_error(t, T_ref)  # noqa: E731

    try:
        loop = _numba_loop()
        m = c["m"]
        out_t = np.zeros(16)
        args_nb = (
            100_000,
            1e-3,
            c["w"] ** 2,
            c["g"],
            m,
            c["F_d"],
            c["wd"],
            c["hr6"],
            c["a0"],
            c["c_rep"],
            c["r"],
            c["base"],
            out_t,
        )
        wall = _timeit(lambda: loop(*args_nb))
        loop(*args_nb)
        rows.append(
            dict(
                method="numba scalar loop (f64)",
                ns_per_step=wall / 1e5 * 1e9,
                impact_time_error_us=impact_error(out_t[:8]),
                wall_s=wall,
            )
        )
    except ImportError:
        rows.append(dict(method="numba scalar loop", ns_per_step=None, impact_time_error_us=None, wall_s=None))

    # SciPy event-driven at matched accuracy: the loosest rtol whose impact-time error is no
    # larger than afmjax float32 at 1 ns
    target = rows[0]["impact_time_error_us"]
    chosen = None
    for rtol in (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9):
        T, _, _ = ref.solve(c, 100.0, rtol=rtol, atol=rtol)
        if impact_error(T) <= target:
            chosen = rtol
            break
    chosen = chosen or 1e-9
    wall = _timeit(lambda: ref.solve(c, 100.0, rtol=chosen, atol=chosen), repeat=2)
    T, _, _ = ref.solve(c, 100.0, rtol=chosen, atol=chosen)
    rows.append(
        dict(
            method=f"SciPy DOP853 event-driven (rtol {chosen:g})",
            ns_per_step=wall / 1e5 * 1e9,
            impact_time_error_us=impact_error(T),
            wall_s=wall,
        )
    )

    print(f"{'method':44s} {'XLA options':>12s} {'ns/step':>10s} {'impact t err [us]':>18s} {'wall [s]':>9s}")
    for r in rows:
        ns = f"{r['ns_per_step']:.1f}" if r["ns_per_step"] is not None else "n/a"
        err = f"{r['impact_time_error_us']:.2e}" if r["impact_time_error_us"] is not None else "-"
        wall = f"{r['wall_s']:.3f}" if r["wall_s"] is not None else "-"
        print(f"{r['method']:44s} {r.get('xla', '-'):>12s} {ns:>10s} {err:>18s} {wall:>9s}")
    scipy_ns = rows[-1]["ns_per_step"]
    batch_ns = next(r["ns_per_step"] for r in rows if r.get("xla") == "afmjax" and "vmap batch" in r["method"])
    print(f"batch (f32) vs looping SciPy at matched accuracy: {scipy_ns / batch_ns:.0f}x faster per trajectory")
    from machine import machine_info

    meta = machine_info("numba", "scipy") | {"quick": args.quick}
    os.makedirs("results", exist_ok=True)
    with open(os.path.join("results", "bench_simulate.json"), "w") as fh:
        json.dump(dict(meta=meta, rows=rows), fh, indent=2)
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
