"""Plots of a tuning comparison and of a sweep (matplotlib, Agg)."""

from __future__ import annotations

import os

import numpy as np

import afmjax as aj

__all__ = ["plot_tuning", "plot_history", "plot_responses", "plot_gains", "plot_sweep"]


def _plt():
    import sys

    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:  # a notebook that imported pyplot keeps its backend
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _log_edges(centres):
    """Cell edges around log-spaced centres (geometric midpoints, the end cells as wide as their
    neighbours): with shading='nearest' on log axes the first row and column fall off the plot."""
    c = np.log(np.asarray(centres, dtype=float))
    if c.size == 1:
        return np.exp(c[0] + np.array([-0.5, 0.5]))
    mid = 0.5 * (c[1:] + c[:-1])
    return np.exp(np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]]))


MARKERS = ("o", "s", "D", "^", "v", "P", "X", "*")  # one per method, hollow: coinciding gains stay visible


def _heat(ax, values, z, n, title, **kw):
    kp = values[:, 0].reshape(n, n)[:, 0]
    ki = values[:, 1].reshape(n, n)[0]
    im = ax.pcolormesh(_log_edges(ki), _log_edges(kp), z.reshape(n, n), shading="flat", **kw)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Ki [1/s]")
    ax.set_ylabel("Kp [-]")
    ax.set_title(title)
    return im


def plot_sweep(values, objective, labels, n, path=None):
    """Heat maps over (Ki, Kp): log10 of the robust objective, and the motion regime; written to
    ``path``, or returned as (figure, (objective axes, regime axes)) without one."""
    from matplotlib.colors import ListedColormap

    from .sweep import REGIMES

    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    z = np.where(np.isfinite(objective), np.log10(np.maximum(objective, 1e-30)), np.nan)
    fig.colorbar(_heat(a, values, z, n, "log10 objective [nm^2 s]", cmap="viridis"), ax=a)
    cmap = ListedColormap(["tab:green", "tab:orange", "tab:red", "black"])
    im = _heat(b, values, labels.astype(float), n, "regime", cmap=cmap, vmin=-0.5, vmax=3.5)
    bar = fig.colorbar(im, ax=b, ticks=range(4))
    bar.ax.set_yticklabels(REGIMES)
    if path is None:
        return fig, (a, b)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def _save(fig, path):
    if path is None:
        return fig
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return None


def plot_history(history, path=None):
    """The gradient tuner's smooth objective (followed) and exact objective (judged) per iteration
    (`tuning.autotune.TuneResult.history`); written to ``path``, or returned without one."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8), constrained_layout=True)
    ax.semilogy(
        [r["iteration"] for r in history], [r["smooth_objective"] for r in history], "o-", label="smooth (followed)"
    )
    ex = [(r["iteration"], r["exact_objective"]) for r in history if r["exact_objective"] is not None]
    ax.semilogy(*zip(*ex, strict=True), "s-", label="exact (judged)")
    went_on = next((r for r in history if r.get("chain") == "continued"), None)
    if went_on is not None:  # `tuning.raced`: the race's winner goes on from here
        ax.axvline(went_on["iteration"] - 0.5, color="0.5", ls=":", label=f"chain {history[0]['chain']} won the race")
    ax.set_xlabel("iteration")
    ax.set_ylabel("robust objective [nm^2 s]")
    ax.legend()
    return _save(fig, path)


def plot_responses(traces, surfaces, prep, path=None):
    """Every method's amplitude error A_r - A [nm] on every surface against time: ``traces``
    {method: (surfaces, records) estimated amplitude [nm]} on ``prep``'s runs."""
    plt = _plt()
    fig, axes = plt.subplots(
        len(surfaces), 1, figsize=(7, 2.4 * len(surfaces)), sharex=True, constrained_layout=True, squeeze=False
    )
    setpoint = float(aj.setpoint_nm(prep.params, prep.control))
    for method, est in traces.items():
        t_ms = np.arange(1, est.shape[1] + 1) * prep.run.record_every * prep.run.dt * 1e3
        for ax, row in zip(axes[:, 0], est, strict=True):
            ax.plot(t_ms, setpoint - row, lw=0.8, label=method)
    for ax, name in zip(axes[:, 0], surfaces, strict=True):
        ax.set_ylabel(f"{name}: A_r - A [nm]")
    axes[0, 0].legend(ncol=len(traces), fontsize=8)
    axes[-1, 0].set_xlabel("t [ms]")
    return _save(fig, path)


def plot_gains(grid, results, path=None):
    """The grid's objective over (Ki, Kp) with every method's gains marked."""
    plt = _plt()
    n = int(round(np.sqrt(len(grid["objective"]))))
    fig, ax = plt.subplots(figsize=(6, 4.5), constrained_layout=True)
    obj = np.asarray(grid["objective"])
    z = np.where(np.isfinite(obj), np.log10(np.maximum(obj, 1e-30)), np.nan)
    fig.colorbar(_heat(ax, np.asarray(grid["values"]), z, n, "log10 objective, exact [nm^2 s]"), ax=ax)
    for k, r in enumerate(results):
        ax.plot(
            r["gains"].get("ki", np.nan),
            r["gains"].get("kp", np.nan),
            MARKERS[k % len(MARKERS)],
            mfc="none",
            mec="w",
            mew=1.8,
            ms=12 - 1.2 * k,
            label=r["method"],
        )
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_tuning(out, extra, prep, folder):
    """Writes history.png (`plot_history`), responses.png (`plot_responses`) and gains.png
    (`plot_gains`) into ``folder``, for the parts ``extra`` holds."""
    if "history" in extra:
        plot_history(extra["history"], os.path.join(folder, "history.png"))
    if "traces" in extra:
        plot_responses(extra["traces"], out["problem"]["surfaces"], prep, os.path.join(folder, "responses.png"))
    if "grid" in extra:
        plot_gains(extra["grid"], out["results"], os.path.join(folder, "gains.png"))
