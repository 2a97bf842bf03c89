"""Thermal noise and viscous dissipation against theory: equipartition on thesis-bimodal (long run),
the thermal tune's fit, float32 against float64, the Kelvin-Voigt contact's energy and phase,
and the thermal force's cost per step.

    python experiments/thermal_check.py [--quick]

Prints one table per check and writes results/thermal_check.json with the machine and versions.
Takes ~8 min on 2 cores (--quick: ~1 min, looser statistics).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation


def equipartition_rows(quick):
    import afmjax as aj
    from afmjax.thermal import equipartition

    p = aj.get_preset("thesis-bimodal").params
    # 256 trajectories x 3200 periods of mode 0 (65 ms each): 17 s of thermal motion in all, ~1e4
    # amplitude correlation times of mode 0 (2 Q / w = 1.66 ms), a ~1 % statistical error
    trajectories, periods = (64, 800) if quick else (256, 3200)
    t0 = time.perf_counter()
    e = equipartition(p, temperature=300.0, periods=periods, trajectories=trajectories, seed=0)
    wall = time.perf_counter() - t0
    rows = []
    for i in range(p.n_modes):
        rows.append(
            dict(
                mode=i,
                variance_nm2=e.variance[i] * 1e18,
                expected_nm2=e.expected[i] * 1e18,
                ratio=e.variance[i] / e.expected[i],
                ratio_se=e.variance_se[i] / e.expected[i],
            )
        )
    return dict(trajectories=trajectories, periods=periods, wall_s=wall, rows=rows)


def precision_rows(quick):
    """float32 and float64 in their own processes (x64 on slows float32 runs, see bench_simulate)."""
    rows = {}
    for part in ("f32", "f64"):
        cmd = [sys.executable, __file__, "--part", part] + (["--quick"] if quick else [])
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows[part] = json.loads(out.strip().splitlines()[-1])
    return rows


def _precision_part(x64, quick):
    import jax

    jax.config.update("jax_enable_x64", x64)
    import afmjax as aj
    from afmjax.thermal import equipartition

    p = aj.get_preset("thesis-bimodal").params
    e = equipartition(p, temperature=300.0, periods=400 if quick else 1600, trajectories=64, seed=7, x64=x64)
    return dict(ratio=(e.variance / e.expected).tolist(), ratio_se=(e.variance_se / e.expected).tolist())


def tune_rows(quick):
    import afmjax as aj
    from afmjax.thermal import fit_modes, thermal_spectrum

    out = []
    for name, traj, seg in (("tapping", 64, 32), ("thesis-bimodal", 64 if quick else 128, 2 if quick else 4)):
        p = aj.get_preset(name).params
        t0 = time.perf_counter()
        spectrum = thermal_spectrum(p, temperature=300.0, trajectories=traj, segments=seg, seed=3)
        wall = time.perf_counter() - t0
        for i, fit in enumerate(fit_modes(spectrum, p)):
            out.append(
                dict(
                    preset=name,
                    mode=i,
                    segments=spectrum.segments,
                    wall_s=wall,
                    f_ratio=fit.frequency_hz / float(p.f[i]),
                    q_ratio=fit.quality_factor / float(p.Q[i]),
                    k_ratio=fit.stiffness_n_m / float(p.k[i]),
                )
            )
    return out


def viscous_rows():
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import afmjax as aj
    from afmjax.reductions import Acc

    p = aj.replace(aj.get_preset("tapping").params, base=40e-9)
    run = aj.make_run(
        p, dt=1e-9, periods=400, window=20, impact="none", start="free", x64=True, records=40, viscous=True
    )  # compiled in: eta is vmapped from 0
    etas = (0.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0)

    def one(eta):
        r = aj.simulate(aj.replace(p, eta=eta), aj.flat(0.0), run)
        amp, ph = aj.tone_lockin(r, p)
        return r.acc, amp[0], ph[0]

    acc, amp, ph = (np.asarray(a) for a in jax.jit(jax.vmap(one))(jnp.asarray(etas)))
    A = Acc(1, 1)
    k, Q, A0 = float(p.k[0]), float(p.Q[0]), float(p.drive_amplitude[0])
    w0, w = 2 * math.pi * float(p.f[0]), 2 * math.pi * float(p.drive_frequency[0])
    m = k / w0**2
    F0 = m * A0 * abs(complex(w0**2 - w**2, w0 * w / Q))
    a = amp * 1e-9
    e_phase = (-math.pi * F0 * a * np.sin(ph) - math.pi * m * w0 * w * a**2 / Q) / 1e-18
    rows = []
    for i, eta in enumerate(etas):
        get = lambda n, i=i: acc[i, A.index(n)] / 20.0  # noqa: E731
        balance = get("drive_work") - get("damping_loss") - (get("energy_end") - get("energy_start"))
        rows.append(
            dict(
                eta_pa_s=eta,
                viscous_aj=get("viscous"),
                dissipated_aj=get("dissipated"),
                balance_aj=balance,
                phase_formula_aj=e_phase[i] - e_phase[0],
                amplitude_nm=amp[i],
                phase_deg=math.degrees(ph[i]),
            )
        )
    return rows


def cost_rows(quick):
    import dataclasses

    import jax
    import jax.numpy as jnp

    import afmjax as aj
    from afmjax.loop import make_control

    batch = 256 if quick else 1024
    p = aj.get_preset("tapping").params
    hot = aj.replace(p, temperature=300.0)
    keys = jax.random.split(jax.random.key(0), batch)
    bases = 40e-9 + 1e-12 * jnp.arange(batch)
    control, spec = make_control("pi", kp=3.0, ki=6.6e4, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3)
    cases = []
    for label, kw in (
        ("fixed base, full observation", dict(window=1, records=50)),
        ("closed loop, loop observation (the tuner's)", dict(window=60, records=20, loop=spec, observe="loop")),
    ):
        for temp, params in (("off", p), ("300 K", hot)):
            run = aj.make_run(params, dt=8e-9, periods=60, impact="reset", start="free", **kw)
            ctrl = control if "loop" in kw else None

            def f(k, b, params=params, run=run, ctrl=ctrl):
                key = k if run.noise else None
                return aj.simulate(dataclasses.replace(params, base=b), aj.flat(0.0), run, key=key, control=ctrl).state

            fn = jax.jit(jax.vmap(f))
            jax.block_until_ready(fn(keys, bases))
            cases.append((label, temp, run, fn))
    best = {}
    for _ in range(3 if quick else 5):  # interleaved: a shared machine's drift hits both alike
        for label, temp, run, fn in cases:
            t0 = time.perf_counter()
            jax.block_until_ready(fn(keys, bases))
            ns = (time.perf_counter() - t0) / (batch * run.n_steps) * 1e9
            best[(label, temp)] = min(best.get((label, temp), math.inf), ns)
    rows = []
    for label in dict.fromkeys(c[0] for c in cases):
        off, on = best[(label, "off")], best[(label, "300 K")]
        rows.append(dict(case=label, batch=batch, ns_off=off, ns_thermal=on, ratio=on / off))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller runs (~1 min)")
    ap.add_argument("--part", choices=("f32", "f64"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.part:
        print(json.dumps(_precision_part(args.part == "f64", args.quick)))
        return
    out = {}
    prec = precision_rows(args.quick)
    out["precision"] = prec
    print("float32 vs float64, thesis-bimodal, <z_i^2> / (k_B T / k_i), 64 trajectories each:")
    for i in range(2):
        r32, s32 = prec["f32"]["ratio"][i], prec["f32"]["ratio_se"][i]
        r64, s64 = prec["f64"]["ratio"][i], prec["f64"]["ratio_se"][i]
        print(
            f"  mode {i}: f32 {r32:.4f} +- {s32:.4f}, f64 {r64:.4f} +- {s64:.4f}, "
            f"difference {(r32 - r64) / math.hypot(s32, s64):+.2f} standard errors"
        )
    eq = equipartition_rows(args.quick)
    out["equipartition"] = eq
    print(
        f"\nequipartition, thesis-bimodal at 300 K ({eq['trajectories']} trajectories x {eq['periods']} periods, "
        f"{eq['wall_s']:.0f} s):"
    )
    print(f"  {'mode':>4} {'<z^2> [nm^2]':>14} {'k_B T/k [nm^2]':>15} {'ratio':>8} {'+- se':>7}")
    for r in eq["rows"]:
        print(
            f"  {r['mode']:>4} {r['variance_nm2']:14.5g} {r['expected_nm2']:15.5g} {r['ratio']:8.4f} "
            f"{r['ratio_se']:7.4f}"
        )
    tune = tune_rows(args.quick)
    out["thermal_tune"] = tune
    print("\nthermal tune (fit / parameter):")
    print(f"  {'preset':16} {'mode':>4} {'segments':>8} {'f':>9} {'Q':>8} {'k':>8} {'wall s':>7}")
    for r in tune:
        print(
            f"  {r['preset']:16} {r['mode']:>4} {r['segments']:>8} {r['f_ratio']:9.6f} {r['q_ratio']:8.4f} "
            f"{r['k_ratio']:8.4f} {r['wall_s']:7.0f}"
        )
    visc = viscous_rows()
    out["viscous"] = visc
    print("\nKelvin-Voigt contact, tapping at b = 40 nm (aJ per period; phase formula minus its eta = 0 reading):")
    head = ("eta Pa s", "integral", "dissipated", "balance", "phase", "A nm", "phi deg")
    print("  " + " ".join(f"{h:>10}" for h in head))
    for r in visc:
        print(
            f"  {r['eta_pa_s']:9.0f} {r['viscous_aj']:10.5g} {r['dissipated_aj']:11.5g} {r['balance_aj']:10.5g} "
            f"{r['phase_formula_aj']:10.5g} {r['amplitude_nm']:8.3f} {r['phase_deg']:8.3f}"
        )
    cost = cost_rows(args.quick)
    out["cost"] = cost
    print("\nthermal force's cost per trajectory-step (best of interleaved repeats):")
    for r in cost:
        print(
            f"  {r['case']:46} batch {r['batch']}: off {r['ns_off']:.1f} ns, 300 K {r['ns_thermal']:.1f} ns, "
            f"ratio {r['ratio']:.2f}"
        )
    sys.path.insert(0, os.path.dirname(__file__))
    from machine import machine_info

    out["meta"] = machine_info("scipy") | {"quick": args.quick}
    os.makedirs("results", exist_ok=True)
    with open(os.path.join("results", "thermal_check.json"), "w") as fh:
        json.dump(out, fh, indent=2, default=float)
    print(json.dumps(out["meta"]))


if __name__ == "__main__":
    main()
