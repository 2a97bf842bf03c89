"""Gradient estimators for the tuner, against central differences of the exact objective.

    python experiments/gradient_estimators.py [--replicas 8] [--periods 600] [--h 0.1]

The tuned vector is grad-q's: log Kp, log Ki, log lock-in bandwidth, log Q_eff. The reference
at each point is the central difference (step ``--h`` in log units) of the exact replica-mean
robust objective, every evaluation on the same replicas (common random numbers), all 8 in one
vmapped call; its own noise is estimated from the replicas (a per-replica central difference,
standard error of the mean). Candidates:

- ``ad-T``: reverse mode through the smooth surrogate, truncated to T-period segments;
- ``fwd-20``: forward mode (one jvp per setting) through the same, T = 20;
- ``gs-K``: antithetic Gaussian smoothing of the exact objective, K directions of scale
  ``--sigma`` (log units), g = mean_k u_k (f(x + s u_k) - f(x - s u_k)) / (2 s), one vmapped call;
- ``blend``: the AD (T = 20) and Gaussian-smoothing estimates combined with the inverse-variance
  weight of Suh et al. (ICML 2022): alpha = var(GS) / (var(GS) + var(AD)), both variances taken
  over replicas (the AD one from per-replica gradients).

Prints, per point and estimator, the cosine to the reference, |g| / |g_ref| and the seconds it
cost; writes results/gradient_estimators.json with the machine and versions.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from machine import results_path

import afmjax

afmjax.configure_xla()  # its XLA options, before the first JAX computation

sys.path.insert(0, os.path.dirname(__file__))

NAMES = ("kp", "ki", "lockin_bandwidth", "q_effective")
POINTS = {
    "ZN": (14.09, 6.55e4, 2e4, 100.0),
    "best found (grad-q)": (3.10, 2.75e4, 2.39e4, 38.9),
    "near the stability edge": (25.0, 1.2e5, 2e4, 50.0),
    "between 1": (7.0, 4.2e4, 2.2e4, 60.0),
    "between 2": (3.0, 6.6e4, 2e4, 25.0),
}


def _timed(fn, *args):
    jax.block_until_ready(fn(*args))  # compile
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replicas", type=int, default=8)
    ap.add_argument("--periods", type=float, default=600.0)
    ap.add_argument("--h", type=float, default=0.1, help="central-difference step in log units (default 0.1)")
    ap.add_argument("--sigma", type=float, default=0.1, help="Gaussian smoothing scale in log units (default 0.1)")
    ap.add_argument("--directions", type=int, default=8, help="Gaussian smoothing directions (default 8)")
    ap.add_argument("--points", default=",".join(POINTS), help="comma separated subset of the points")
    ap.add_argument("--out", default=results_path("gradient_estimators.json"))
    args = ap.parse_args(argv)

    from machine import machine_info, save_record

    import tuning
    from tuning.autotune import value_and_gradient
    from tuning.objective import configure, surface_metrics

    problem = tuning.make_problem(periods=args.periods)
    exact = tuning.replicate(tuning.prepare(problem), args.replicas, offset=1000)  # runs no tuner selected on
    smooth = tuning.replicate(tuning.prepare(problem, mode="smooth"), args.replicas, offset=1000)
    dim = len(NAMES)

    def per_replica(prep, lg, truncate=None):
        params, control = configure(prep, NAMES, jnp.exp(lg))
        runs = surface_metrics(prep, control, params=params, per_replica=True, truncate=truncate)
        return jnp.mean(runs[:, :, 0], axis=0)  # robust mean over surfaces, per replica

    exact_batch = jax.jit(jax.vmap(lambda lg: per_replica(exact, lg)))

    def smooth_value(lg, truncate):
        return jnp.mean(per_replica(smooth, lg, truncate))

    ad = {T: jax.jit(jax.value_and_grad(lambda lg, T=T: smooth_value(lg, T))) for T in (10.0, 20.0, 50.0)}
    fwd = jax.jit(value_and_gradient(lambda lg: smooth_value(lg, 20.0), "forward"))
    # per-replica AD gradients (for the blend's variance): the jacobian of the replica vector
    ad_rep = jax.jit(jax.jacrev(lambda lg: per_replica(smooth, lg, 20.0)))
    rng = np.random.default_rng(0)
    u = rng.standard_normal((args.directions, dim))
    rows = []
    chosen = [p for p in args.points.split(",") if p]
    for label in chosen:
        x = jnp.log(jnp.asarray(POINTS[label], dtype=exact.initial.dtype))
        eye = np.eye(dim)
        probes = np.concatenate([np.asarray(x) + args.h * eye, np.asarray(x) - args.h * eye])
        f_cd, t_cd = _timed(exact_batch, jnp.asarray(probes, dtype=x.dtype))
        f_cd = np.asarray(f_cd, dtype=float)  # (2 dim, replicas)
        per_rep_cd = (f_cd[:dim] - f_cd[dim:]) / (2 * args.h)  # (dim, replicas)
        g_ref = per_rep_cd.mean(axis=1)
        ref_se = per_rep_cd.std(axis=1) / np.sqrt(args.replicas - 1)
        f0 = float(np.mean(np.asarray(exact_batch(x[None]))[0]))

        estimates, costs = {}, {}
        for T, fn in ad.items():
            (_, g), costs[f"ad-{T:g}"] = _timed(fn, x)
            estimates[f"ad-{T:g}"] = np.asarray(g, dtype=float)
        (_, g), costs["fwd-20"] = _timed(fwd, x)
        estimates["fwd-20"] = np.asarray(g, dtype=float)
        s = args.sigma
        gs_probes = np.concatenate([np.asarray(x) + s * u, np.asarray(x) - s * u])
        f_gs, costs[f"gs-{args.directions}"] = _timed(exact_batch, jnp.asarray(gs_probes, dtype=x.dtype))
        f_gs = np.asarray(f_gs, dtype=float)
        diff = (f_gs[: args.directions] - f_gs[args.directions :]) / (2 * s)  # (K, replicas)
        per_rep_gs = np.einsum("kr,kd->dr", diff, u) / args.directions
        g_gs = per_rep_gs.mean(axis=1)
        estimates[f"gs-{args.directions}"] = g_gs
        jac, t_rep = _timed(ad_rep, x)
        jac = np.asarray(jac, dtype=float).T  # (dim, replicas)
        var_ad = float(np.sum(jac.var(axis=1)) / args.replicas)
        var_gs = float(np.sum(per_rep_gs.var(axis=1)) / args.replicas)
        alpha = var_gs / (var_gs + var_ad) if np.isfinite(var_ad) and (var_gs + var_ad) > 0 else 0.0
        estimates["blend"] = alpha * jac.mean(axis=1) + (1 - alpha) * g_gs
        costs["blend"] = t_rep + costs[f"gs-{args.directions}"]
        for name, g in estimates.items():
            finite = bool(np.all(np.isfinite(g)))
            cos = float(g @ g_ref / (np.linalg.norm(g) * np.linalg.norm(g_ref))) if finite else float("nan")
            ratio = float(np.linalg.norm(g) / np.linalg.norm(g_ref)) if finite else float("nan")
            rows.append(
                {
                    "point": label,
                    "estimator": name,
                    "cosine": cos,
                    "magnitude_ratio": ratio,
                    "seconds": costs[name],
                    "gradient": g.tolist(),
                }
            )
        rows.append(
            {
                "point": label,
                "estimator": "reference (central differences)",
                "cosine": 1.0,
                "magnitude_ratio": 1.0,
                "seconds": t_cd,
                "gradient": g_ref.tolist(),
                "standard_error": ref_se.tolist(),
                "objective": f0,
                "blend_alpha": alpha,
            }
        )
        print(
            f"\n{label}: exact objective {f0:.3e}, reference |g| {np.linalg.norm(g_ref):.3e} "
            f"(se per entry {' '.join(f'{v:.1e}' for v in ref_se)}), blend alpha {alpha:.2f}"
        )
        print(f"{'estimator':34} {'cosine':>7} {'|g|/|ref|':>10} {'seconds':>8}")
        for r in rows:
            if r["point"] == label:
                print(f"{r['estimator']:34} {r['cosine']:7.3f} {r['magnitude_ratio']:10.3g} {r['seconds']:8.2f}")
    record = {"machine": machine_info("optax"), "settings": vars(args), "names": NAMES, "rows": rows}
    save_record(args.out, record)
    print(f"\nwritten: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
