"""Forward against reverse mode for the gradient tuner's derivative, on the default problem.

    python experiments/gradient_modes.py [--periods 600] [--repeat 3]

The tuner differentiates the smooth-mode robust objective over every calibration surface with
respect to log Kp and log Ki (2 parameters), truncated to 20-period segments by default. With
so few parameters, forward mode (one jvp per parameter, batched) needs no reverse pass and no
replay of checkpointed chunks. Prints, per point and truncation, the seconds of the forward
value alone, of reverse-mode and forward-mode value-and-gradient, their ratio to the forward
value, and the two gradients' largest relative difference; writes results/gradient_modes.json
with the machine and versions.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

sys.path.insert(0, os.path.dirname(__file__))

POINTS = {"start (1, 1e4)": (1.0, 1e4), "gentle (3, 2e4)": (3.0, 2e4), "ZN (14.1, 6.6e4)": (14.1, 6.6e4)}


def _best(fn, x, repeat):
    jax.block_until_ready(fn(x))  # compile
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=float, default=600.0, help="tracking run length (default 600, the tune's)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    import tuning
    from tuning.autotune import value_and_gradient
    from tuning.objective import combine, surface_metrics, with_gains

    problem = tuning.make_problem(periods=args.periods)
    smooth = tuning.prepare(problem, mode="smooth")
    names = ("kp", "ki")
    steps = smooth.run.n_steps * smooth.initial.shape[0]
    rows = []
    for truncate in (20.0, None):

        def loss(lg, truncate=truncate):
            metrics = surface_metrics(smooth, with_gains(smooth.control, names, jnp.exp(lg)), truncate=truncate)
            return combine(metrics)

        value = jax.jit(loss)
        rev = jax.jit(value_and_gradient(loss, "reverse"))
        fwd = jax.jit(value_and_gradient(loss, "forward"))
        for label, (kp, ki) in POINTS.items():
            x = jnp.log(jnp.asarray([kp, ki], dtype=smooth.initial.dtype))
            t_value = _best(value, x, args.repeat)
            t_rev = _best(rev, x, args.repeat)
            t_fwd = _best(fwd, x, args.repeat)
            v_r, g_r = (np.asarray(a, dtype=float) for a in rev(x))
            v_f, g_f = (np.asarray(a, dtype=float) for a in fwd(x))
            scale = np.max(np.abs(g_r))
            rel = float(np.max(np.abs(g_f - g_r)) / scale) if scale > 0 and np.isfinite(scale) else float("nan")
            rows.append(
                dict(
                    point=label,
                    truncate=truncate,
                    value_s=t_value,
                    reverse_s=t_rev,
                    forward_s=t_fwd,
                    reverse_x=t_rev / t_value,
                    forward_x=t_fwd / t_value,
                    value_ns_per_step=t_value / steps * 1e9,
                    forward_ns_per_step=t_fwd / steps * 1e9,
                    reverse_ns_per_step=t_rev / steps * 1e9,
                    gradient_reverse=g_r.tolist(),
                    gradient_forward=g_f.tolist(),
                    relative_difference=rel,
                    value_difference=float(abs(v_f - v_r) / abs(v_r)),
                )
            )
            r = rows[-1]
            print(
                f"{label:18} truncate {str(truncate):5}: value {t_value:6.2f} s, reverse {t_rev:6.2f} s "
                f"({r['reverse_x']:.1f}x), forward {t_fwd:6.2f} s ({r['forward_x']:.1f}x); "
                f"gradients differ by {rel:.1e} (reverse {g_r[0]:.4g}, {g_r[1]:.4g})",
                flush=True,
            )
    print(f"\n{'point':18} {'truncate':>8} {'value ns/step':>14} {'reverse':>8} {'forward':>8} {'rel. diff':>10}")
    for r in rows:
        print(
            f"{r['point']:18} {str(r['truncate']):>8} {r['value_ns_per_step']:14.0f} {r['reverse_x']:7.1f}x "
            f"{r['forward_x']:7.1f}x {r['relative_difference']:10.1e}"
        )
    from machine import machine_info

    meta = machine_info("optax") | {"periods": args.periods, "trajectory_steps": steps}
    os.makedirs("results", exist_ok=True)
    with open(os.path.join("results", "gradient_modes.json"), "w") as fh:
        json.dump(dict(meta=meta, rows=rows), fh, indent=2)
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
