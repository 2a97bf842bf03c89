"""The judge: one gain set's exact-mode metrics on every replicated run of a prepared problem.

`evaluate` compiles one judge per judged problem and gain names and reuses it for every method
judged there, so that the comparison's methods are judged by the same compiled program.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import afmjax as aj

from .objective import configured, surface_metrics
from .problem import Prepared

__all__ = ["Judged", "evaluate"]


class Judged(NamedTuple):
    """Exact-mode judgement of one gain set: ``metrics`` (surfaces, `METRICS`) replica means,
    ``se`` their standard errors, ``traces`` the first replica's estimated amplitude per record
    [nm] (or None), ``runs`` (surfaces, replicas, `METRICS`) every run's own metrics."""

    metrics: np.ndarray
    se: np.ndarray
    traces: np.ndarray | None
    runs: np.ndarray


def evaluate(prep: Prepared, gains: dict, *, traces: bool = False) -> Judged:
    """Judge ``gains`` {name: SI value} (loop settings, or `INSTRUMENT` ones, see
    `tuning.objective.configure`) on ``prep``'s exact-mode runs."""
    names = tuple(gains)
    values = np.asarray([float(gains[n]) for n in names])
    runs, est = _judging(prep, names, traces)(values)
    runs = np.asarray(runs, dtype=float)
    metrics = runs.mean(axis=1)
    se = runs.std(axis=1) / np.sqrt(max(prep.replicas - 1, 1))
    return Judged(metrics, se, None if est is None else np.asarray(est, dtype=float), runs)


_JUDGING: dict = {}  # (id(prep), names, traces) -> (prep, compiled judge): what `evaluate` reuses


def _judging(prep: Prepared, names: tuple, traces: bool):
    """The compiled judge of the gains ``names`` on ``prep``: values -> (per-replica metrics, the
    first replica's amplitude estimate per surface or None), the runs split over the host's
    devices. One per judged problem, reused for every method judged on it (run op by op on one
    core, the judge took 2.4x as long: 22.7 s against 9.5 s for 96 four-line runs on 2 cores)."""
    key = (id(prep), names, traces)
    hit = _JUDGING.get(key)
    if hit is not None and hit[0] is prep:
        return hit[1]

    def judge(values):
        tuned, control = configured(prep, names, values)
        runs = surface_metrics(tuned, control, per_replica=True, devices=True)
        if not traces:
            return runs, None

        def one(surface, y0, key=None):
            return aj.simulate(tuned.params, surface, tuned.run, initial=y0, control=control, key=key).trace.estimate

        first = slice(None, None, tuned.replicas)
        single = jax.tree.map(lambda a: a[first], tuned.surfaces)
        if np.ndim(single.p) == 3:  # blocks of lines (a family's or a specimen's): the first line's trace
            single = jax.tree.map(lambda a: a[:, 0], single)
        keys = () if tuned.keys is None else (jnp.asarray(tuned.keys[first]),)
        return runs, aj.devices.lane_vmap(one)(single, tuned.initial[first], *keys)

    compiled = jax.jit(judge)
    if len(_JUDGING) >= 16:  # judges of finished comparisons go first
        _JUDGING.pop(next(iter(_JUDGING)))
    _JUDGING[key] = (prep, compiled)
    return compiled
