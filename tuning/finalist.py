"""The final pick: a search's best few points re-selected on fresh runs that no search selected on.

A search keeps the point with the lowest exact objective on its selecting runs. Over an impacting
orbit that value is a noisy sample of the expectation, and the lowest of many noisy samples is
biased low (the winner's curse): which point wins then depends on the search path and on the
last bits of the arithmetic more than on the loop. `final_pick` takes `FINALISTS` distinct
points, the search chains' best in turn, and re-selects among them by the same objective (budget
and envelope included) on `FINAL_REPLICAS` fresh runs per surface: the streams past the judging
and the selecting ones, common to every finalist. The judging runs stay untouched: the pick is still
judged on runs nothing selected on. An ``incumbent``, the loop the user has already (ZN-PI's, in
the search's vector), runs among the finalists: a search that found nothing better than it on the
fresh runs returns it, rather than a point that only its selecting runs' luck put first; and
it replaces the incumbent only where it is better by a resolved margin: its run-by-run scores
(`tuning.objective.run_scores`, paired on the common runs) lower by more than `RESOLVE_Z`
standard errors of the mean difference. A search that cannot tell its best from the manual loop
on as many runs as it selected on has not found a better loop.
"""

from __future__ import annotations

import jax
import numpy as np

import afmjax as aj

from .objective import run_scores
from .problem import Prepared, replicate

__all__ = ["FINALISTS", "FINAL_REPLICAS", "RESOLVE_Z", "finalists", "final_pick", "fresh_runs", "paired_margin"]

FINALISTS = 6  # points re-selected (one vmapped call, one compiled program per tuned vector)
FINAL_REPLICAS = 8  # fresh runs per surface: as many as the tuners select on
RESOLVE_Z = 2.0  # standard errors by which a finalist must beat the incumbent (the budget's own margin)


def paired_margin(mine, theirs) -> dict:
    """The mean run-by-run difference ``mine`` - ``theirs`` (two loops' scores on the same runs)
    and its standard error: {'mean', 'se', 'resolved_better'} (the mean below -`RESOLVE_Z` se)."""
    d = np.asarray(mine, float) - np.asarray(theirs, float)
    if not np.all(np.isfinite(d)):
        return {"mean": float("nan"), "se": float("nan"), "resolved_better": False}
    se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("inf")
    mean = float(np.mean(d))
    return {"mean": mean, "se": se, "resolved_better": bool(mean + RESOLVE_Z * se < 0.0)}


def finalists(groups, *, keep: int = FINALISTS, rtol: float = 1e-6) -> list:
    """The ``keep`` best distinct points of ``groups``: per search chain, an iterable of
    (objective, {name: value}) pairs. The chains take turns, each giving its best point not yet
    taken, so that every chain's region is among the finalists (one chain's late iterates lie
    within the noise of each other: re-selecting among those alone selects the noise). Points
    whose every value lies within ``rtol`` of a kept one's are skipped, as are non-finite
    objectives. Returns (objective, gains) pairs in the order taken."""
    # by objective alone (stable): equal objectives, e.g. grid points that all lost the tip alike, keep their order
    queues = [
        sorted(((float(v), dict(g)) for v, g in group if np.isfinite(float(v))), key=lambda p: p[0]) for group in groups
    ]
    kept = []

    def taken(gains):
        return any(all(abs(gains[n] / g[n] - 1.0) <= rtol for n in gains) for _, g in kept)

    while len(kept) < keep and any(queues):
        for queue in queues:
            while queue and taken(queue[0][1]):
                queue.pop(0)
            if queue and len(kept) < keep:
                kept.append(queue.pop(0))
    return kept


def fresh_runs(select: Prepared, judging_replicas: int, replicas: int = FINAL_REPLICAS, noise: dict | None = None):
    """``select``'s runs on the streams past the judging ones (``judging_replicas``) and the
    selecting ones: ``replicas`` per surface (`tuning.replicate`'s ``offset``)."""
    noise = dict(noise or {})
    return replicate(select, replicas, offset=judging_replicas + select.replicas, **noise)


_SCORERS: dict = {}  # (id(prep), names, robust, size) -> (prep, compiled): one per fresh problem


def final_pick(fresh: Prepared, groups, *, robust: str = "mean", keep: int = FINALISTS, incumbent=None):
    """Re-select among the ``keep`` `finalists` of ``groups`` (per chain, (selecting objective,
    gains) pairs, gains {name: SI value}, one tuned vector) on ``fresh`` (`fresh_runs`).
    ``incumbent`` ({name: SI value} over the same names, or None): a loop the pick must beat
    there, run as the last finalist in place of the search's ``keep``-th (unless the search
    holds it already), and kept unless the best finalist beats it by a resolved margin
    (`paired_margin`).

    Returns (gains, info): the finalist with the lowest objective there (or the incumbent), and
    ``info`` {'final_replicas', 'finalists': [{gains, selecting, fresh}, ...] in `finalists`'
    order (the incumbent's selecting None), 'picked': its index, 'incumbent': its index or None,
    and with an incumbent 'margin': `paired_margin` of the best finalist against it}. The
    batch is padded to ``keep`` points, so that every search of one vector shares one compiled
    program; a single distinct point is returned without a run (there is nothing to choose)."""
    chosen = finalists(groups, keep=keep)
    if not chosen:
        raise aj.ParameterError("points", groups, "at least one point with a finite objective")
    at = None
    if incumbent is not None:
        if set(incumbent) != set(chosen[0][1]):
            raise aj.ParameterError("incumbent", sorted(incumbent), f"the search's settings {sorted(chosen[0][1])}")
        same = [all(np.isclose(g[n], incumbent[n], rtol=1e-6, atol=0) for n in g) for _, g in chosen]
        held = [i for i, s in enumerate(same) if s]
        if held:
            at = held[0]
        else:
            chosen = [*chosen[: max(keep - 1, 1)], (None, dict(incumbent))]  # the search's best stays
            at = len(chosen) - 1
    if len(chosen) == 1:
        return chosen[0][1], {"final_replicas": fresh.replicas, "finalists": [], "picked": 0, "incumbent": at}
    names = tuple(chosen[0][1])
    values = np.asarray([[g[n] for n in names] for _, g in chosen], dtype=float)
    size = max(keep, len(chosen))  # keep 1: the search's best and the incumbent
    block = np.concatenate([values, np.repeat(values[-1:], size - len(chosen), axis=0)])
    runs = np.asarray(_scorer(fresh, names, robust, size)(block.astype(fresh.initial.dtype)), dtype=float)
    runs = runs[: len(chosen)]  # (finalists, replicas): each run's share of the objective
    scores = np.mean(runs, axis=1)
    scores = np.where(np.isfinite(scores), scores, np.inf)
    best = int(np.argmin(scores))
    rows = [{"gains": g, "selecting": v, "fresh": float(s)} for (v, g), s in zip(chosen, scores, strict=True)]
    info = {"final_replicas": fresh.replicas, "finalists": rows, "picked": best, "incumbent": at}
    if at is not None and best != at:
        info["margin"] = paired_margin(runs[best], runs[at])
        if not info["margin"]["resolved_better"]:
            best = info["picked"] = at
    return chosen[best][1], info


def _scorer(prep: Prepared, names: tuple, robust: str, size: int):
    key = (id(prep), names, robust, size)
    hit = _SCORERS.get(key)
    if hit is not None and hit[0] is prep:
        return hit[1]
    one = lambda v: run_scores(prep, names, v, robust=robust)  # noqa: E731
    compiled = jax.jit(aj.devices.spread_vmap(one))
    if len(_SCORERS) >= 8:
        _SCORERS.pop(next(iter(_SCORERS)))
    _SCORERS[key] = (prep, compiled)
    return compiled
