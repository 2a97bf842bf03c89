"""A space-filling screen of the search box, cheap runs first: where the gradient chains start.

A gradient chain moves its log gains a bounded step an iteration, so where it ends depends on
where it starts and on the path its random directions take. On the default problem grad-ff's
good loops (Kp 3-4, Ki ~2e4, a learning gain 0.5-0.8) lie 1-1.6 natural-log units from ZN-PI's
point, where every chain starts; five seeds' picks from there judged 0.26-0.63 x ZN-PI. The
screen looks at the whole box first, as successive halving does: `SCREEN_POINTS` points of a
Latin hypercube in the log box ``start`` x/÷ `SCREEN_SPAN` (clipped to
`tuning.objective.BOUNDS`; the start itself the first point), each scored by the objective on
one run per surface (the grid's fidelity, one batched sweep); the best `SCREEN_KEEP` are scored
again on the selecting runs, and the chains start from the best of those. Its points join the
final pick's candidates as a chain of their own.
"""

from __future__ import annotations

import numpy as np

import afmjax as aj

from .objective import log_bounds
from .problem import Prepared
from .sweep import objectives

__all__ = ["SCREEN_POINTS", "SCREEN_SPAN", "SCREEN_KEEP", "latin_hypercube", "screen_points", "screen"]

SCREEN_POINTS = 128  # two of the grid's chunks of 64
SCREEN_SPAN = 8.0  # the box's half-width, a factor about the start in every setting
SCREEN_KEEP = 8  # points scored again on the selecting runs: one batch of 8 x (surfaces x 8 runs)


def latin_hypercube(n: int, dims: int, seed: int) -> np.ndarray:
    """(n, dims) points in (0, 1), one in each of n equal strata of every axis, each axis's
    strata in its own random order and each point placed at random within its stratum."""
    if not (isinstance(n, int) and n >= 1 and isinstance(dims, int) and dims >= 1):
        raise aj.ParameterError("n", (n, dims), "at least one point in at least one dimension")
    rng = np.random.default_rng(seed)
    order = np.stack([rng.permutation(n) for _ in range(dims)], axis=1)
    return (order + rng.random((n, dims))) / n


def screen_points(start: dict, *, n: int = SCREEN_POINTS, span: float = SCREEN_SPAN, seed: int = 0):
    """(names, (n, len(names)) SI values): ``start`` ({name: positive SI value}) first, then n - 1
    points of a Latin hypercube (`latin_hypercube`, ``seed``) in log space over ``start``
    x/÷ ``span``, clipped to `tuning.objective.BOUNDS`."""
    if not (np.isfinite(span) and span > 1.0):
        raise aj.ParameterError("span", span, "a factor > 1 about the start")
    names = tuple(start)
    centre = np.log([float(start[k]) for k in names])
    lo, hi = log_bounds(names)
    lo, hi = np.maximum(centre - np.log(span), lo), np.minimum(centre + np.log(span), hi)
    cube = latin_hypercube(n - 1, len(names), seed) if n > 1 else np.zeros((0, len(names)))
    return names, np.exp(np.vstack([np.clip(centre, lo, hi), lo + cube * (hi - lo)]))


def screen(
    cheap: Prepared,
    select: Prepared,
    start: dict,
    *,
    n: int = SCREEN_POINTS,
    keep: int = SCREEN_KEEP,
    span: float = SCREEN_SPAN,
    seed: int = 0,
    robust: str = "mean",
    progress: bool = True,
) -> dict:
    """Screen ``n`` points (`screen_points`) on ``cheap`` (one run per surface), then the best
    ``keep`` on ``select``. Returns {'names', 'values' (n, d), 'objective' (n,) on the cheap
    runs, 'kept': [(objective on select, gains)] best first, 'evaluations': n + keep}."""
    if not (isinstance(keep, int) and 1 <= keep <= n):
        raise aj.ParameterError("keep", keep, f"1 to {n} screened points scored again")
    names, values = screen_points(start, n=n, span=span, seed=seed)
    cheap_scores = objectives(cheap, names, values, robust=robust, progress=progress)[0]
    best = np.argsort(cheap_scores, kind="stable")[:keep]
    again = objectives(select, names, values[best], robust=robust, chunk=keep, progress=False)[0]
    order = np.argsort(again, kind="stable")
    kept = [(float(again[i]), dict(zip(names, values[best[i]].tolist(), strict=True))) for i in order]
    return {
        "names": list(names),
        "values": values,
        "objective": cheap_scores,
        "kept": kept,
        "evaluations": n + keep,
    }
