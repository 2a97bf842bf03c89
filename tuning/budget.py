"""The sample budget a comparison derives from the manual loop (ZN-PI's judged runs), where the
user gives none: what no tuned loop may give the sample beyond, resolved as a selecting set of
runs can resolve it (`tuning.objective.Budget` holds the bounds, `tuning.objective.combine`
charges them)."""

from __future__ import annotations

import numpy as np

import afmjax as aj

from .objective import METRICS
from .problem import Problem, contact_law

__all__ = ["BUDGET_Z", "manual_bounds", "check_force_bound"]

# A bound derived from ZN-PI's runs sits this many standard errors of a selecting mean above
# ZN-PI's own mean: a loop that gives the sample what ZN-PI gives is then charged on ~2 % of the
# selecting sets, not half of them. Without it, on the README's soft lever, ZN-PI's own loop gave
# 0.0389 aJ a period on 8 fresh runs a surface against its 0.0341 on the judging runs, and the
# penalty made its objective there 0.143 (0.037 unpenalised), behind a grid point at 0.063 that
# the judging runs put at 1.8x ZN-PI's error
BUDGET_Z = 2.0


def manual_bounds(judged, dissipation, kind: str, replicas: int):
    """What ZN-PI's ``judged`` runs give the sample, as far as ``replicas`` runs per surface (a
    selecting set) resolve it: on its largest surface the mean plus `BUDGET_Z` standard errors of
    a mean over ``replicas`` runs, of the dissipation [aJ per period] where ``dissipation`` is
    None (else that, the user's bound) and, tuned on the topography (``kind``), of the fraction of
    the run the tip was off the sample (else None)."""

    def bound(name):
        col = METRICS.index(name)
        worst = int(np.argmax(judged.metrics[:, col]))
        runs = np.asarray(judged.runs[worst, :, col], dtype=float)
        spread = float(np.std(runs, ddof=1)) if runs.size > 1 else 0.0
        return float(judged.metrics[worst, col]) + BUDGET_Z * spread / np.sqrt(replicas)

    if dissipation is None:
        dissipation = bound("dissipation_aJ_per_period")
    return dissipation, bound("probe_loss_fraction") if kind == "topography" else None


def check_force_bound(problem: Problem, max_force_nn: float | None, name: str = "max_force_nn") -> None:
    """Refuse a force bound that is not a force > 0 [nN], or one on a problem whose contact is not
    resolved (with the impact law the contact is an impulse the peak force leaves out);
    ``name``: the parameter the error names."""
    if max_force_nn is None:
        return
    if not (np.isfinite(max_force_nn) and max_force_nn > 0):
        raise aj.ParameterError(name, max_force_nn, "a force > 0 nN")
    if contact_law(problem) != "none":
        raise aj.ParameterError(
            name,
            max_force_nn,
            "a problem whose contact is resolved (impact 'none'): with the impact law the contact is an "
            "impulse the peak force leaves out; bound the dissipation instead",
        )
