"""Objectives over a prepared problem: every calibration surface at once under vmap.

`surface_metrics(prep, control)` runs the tracking runs and returns, per surface, the closed-loop
metrics (`METRICS`); `objective(prep, names, values, ...)` turns gain values into one number:
the integrated squared amplitude error (ISE, nm^2 s) plus optional weights on topography RMSE,
peak force and probe loss, robust over the surfaces as their mean or worst case.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

import afmjax as aj

from .problem import Prepared, loop_metrics

__all__ = ["METRICS", "with_gains", "surface_metrics", "combine", "objective"]

METRICS = ("ise_nm2_s", "topography_rmse_nm", "probe_loss_fraction", "peak_force_nN", "late_error_std_nm")


def with_gains(control, names, values):
    """``control`` with the fields ``names`` set to ``values`` (traced values welcome)."""
    return dataclasses.replace(control, **{n: values[i] for i, n in enumerate(names)})


def surface_metrics(prep: Prepared, control, *, spread: bool = False):
    """(surfaces, len(METRICS)) metrics of ``control`` on every surface of ``prep`` (the mean over
    its replicas, `tuning.problem.replicate`); the last, the standard deviation of the loop's
    amplitude estimate over the last fifth of the run, separates a settled loop from one that
    still oscillates. ``spread``: also return the replicas' standard error of each mean."""

    def one(surface, y0):
        result = aj.simulate(prep.params, surface, prep.run, initial=y0, control=control)
        estimate = result.trace[:, 4]
        late = estimate[-max(2, estimate.shape[0] // 5) :]
        return jnp.stack([*loop_metrics(result, prep.params), jnp.std(late)])

    runs = jax.vmap(one)(prep.surfaces, prep.initial)
    runs = runs.reshape(-1, prep.replicas, runs.shape[-1])
    mean = jnp.mean(runs, axis=1)
    if not spread:
        return mean
    return mean, jnp.std(runs, axis=1) / jnp.sqrt(max(prep.replicas - 1, 1))


def combine(metrics, *, robust: str = "mean", weights=(0.0, 0.0, 0.0)):
    """One objective from (surfaces, METRICS) ``metrics``: ISE + w_rmse RMSE + w_force F_peak +
    w_loss loss per surface, then the ``robust`` 'mean' or 'worst' over surfaces."""
    per = metrics[:, 0] + weights[0] * metrics[:, 1] + weights[1] * metrics[:, 3] + weights[2] * metrics[:, 2]
    if robust == "mean":
        return jnp.mean(per)
    if robust == "worst":
        return jnp.max(per)
    raise aj.ParameterError("robust", robust, "mean or worst")


def objective(prep: Prepared, names, values, *, robust: str = "mean", weights=(0.0, 0.0, 0.0)):
    """The robust objective of the gains ``names`` = ``values`` (SI) on ``prep``."""
    return combine(surface_metrics(prep, with_gains(prep.control, names, values)), robust=robust, weights=weights)
