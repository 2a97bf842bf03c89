"""Paired statistics for comparing tuning methods judged on the same replicas.

Every method is judged on the same runs (common random numbers): replica k of surface s is the
same perturbation for every gain set, so a method's error and ZN's on that replica are paired,
and the ratio of their means is estimated far more tightly than either mean alone. `paired_ratio`
gives that ratio and a paired bootstrap interval: replicas are resampled, the same indices for
both methods and independently per surface (the surfaces are different experiments).
"""

from __future__ import annotations

import numpy as np

import afmjax as aj

__all__ = ["paired_ratio", "robust_value"]


def robust_value(per_surface: np.ndarray, robust: str = "mean") -> np.ndarray:
    """The robust objective over the last axis (surfaces): their 'mean' or the 'worst' one."""
    if robust == "mean":
        return np.mean(per_surface, axis=-1)
    if robust == "worst":
        return np.max(per_surface, axis=-1)
    raise aj.ParameterError("robust", robust, "mean or worst")


def paired_ratio(a, b, *, robust: str = "mean", resamples: int = 4000, level: float = 0.95, seed: int = 0) -> dict:
    """Ratio of method ``a`` to method ``b`` on the same runs, with paired bootstrap intervals.

    ``a``, ``b``: (surfaces, replicas) per-run objectives (ISE [nm^2 s]), replica k of surface s
    the same run for both. Returns {'robust': ratio of the robust objectives (`robust_value` of
    the replica means), 'robust_ci': (lo, hi), 'surfaces': per-surface ratios of the means,
    'surfaces_ci': [(lo, hi), ...]}: percentile intervals at ``level`` from ``resamples``
    resamplings of the replica indices (``seed`` fixes them)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 2:
        raise aj.ParameterError(
            "paired runs", f"{a.shape} vs {b.shape}", "two (surfaces, replicas) arrays of one shape"
        )
    if a.shape[1] < 2:
        raise aj.ParameterError("replicas", a.shape[1], "at least 2 replicas per surface for an interval")
    if not (0 < level < 1):
        raise aj.ParameterError("level", level, "a confidence level in (0, 1)")
    n_s, n_r = a.shape
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, n_r, size=(resamples, n_s, n_r))  # the same indices for a and b: paired
    rows = np.arange(n_s)[None, :, None]
    ma, mb = a[rows, pick].mean(axis=2), b[rows, pick].mean(axis=2)  # (resamples, surfaces)
    q = [50 * (1 - level), 50 * (1 + level)]
    per = ma / mb
    rob = robust_value(ma, robust) / robust_value(mb, robust)
    return {
        "robust": float(robust_value(a.mean(axis=1), robust) / robust_value(b.mean(axis=1), robust)),
        "robust_ci": tuple(float(x) for x in np.percentile(rob, q)),
        "surfaces": [float(x) for x in a.mean(axis=1) / b.mean(axis=1)],
        "surfaces_ci": [tuple(float(x) for x in np.percentile(per[:, s], q)) for s in range(n_s)],
    }
