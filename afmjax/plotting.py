"""Plots of a run (matplotlib, Agg backend so they work without a display)."""

from __future__ import annotations

import numpy as np

from . import units
from .observables import impact_list
from .params import Params
from .simulation import Result, Run

__all__ = ["plot_trajectory"]


def plot_trajectory(result: Result, params: Params, run: Run, path: str, *, title: str = "") -> None:
    """Tip position b + z and sample height sigma against time, impacts marked (cf. Fig. 4.1c)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trace = np.asarray(result.trace, dtype=float)
    t_us = (np.arange(1, trace.shape[0] + 1) * run.record_every) * run.dt / units.TIME
    base_nm = params.base / units.LENGTH
    fig, ax = plt.subplots(figsize=(9, 4.2), constrained_layout=True)
    ax.plot(t_us, base_nm + trace[:, 0], lw=0.6, color="tab:blue", label="tip position b + z")
    ax.plot(t_us, trace[:, 1], lw=1.2, color="k", label="sample height sigma")
    times, _ = impact_list(result, run)
    if times.size:
        ti = times / units.TIME
        ax.plot(ti, np.interp(ti, t_us, trace[:, 1]), "o", mfc="none", color="tab:red", ms=5, label="impacts")
    ax.axvspan(
        run.window_start * run.dt / units.TIME,
        run.n_steps * run.dt / units.TIME,
        color="0.9",
        zorder=-1,
        label="observation window",
    )
    ax.set_xlabel("time [us]")
    ax.set_ylabel("height [nm]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.savefig(path, dpi=130)
    plt.close(fig)
