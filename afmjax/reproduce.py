"""The dissertation's chapter 4, reproduced: Figures 4.1 to 4.11, each as written (presets
``thesis-single`` / ``thesis-bimodal``, the ideal estimator A = b - sigma) next to the same
experiment with the instrument-like lock-in loop (``tapping``, or the bimodal cantilever with a
lock-in on mode 1).

Gains: the dissertation's Kp is dimensionless and its Ki is read per microsecond, its time
unit (Ki = 8.5 /us = 8.5e6 /s): with Ki = 8.5 /s nothing would move in its 100 us runs, while
8.5e6 /s brings the flat's error to zero, as section 4.1 reports. `reproduce` writes one PNG
per figure and ``figures.json`` with the numbers each panel shows.
"""

from __future__ import annotations

import json
import math
import os

import jax.numpy as jnp
import numpy as np

from . import units
from .loop import make_control
from .observables import impact_list, record_tones, summary
from .presets import get_preset
from .run import make_run
from .simulation import simulate
from .surfaces import height, named_surface

__all__ = ["FIGURES", "reproduce", "experiment"]

KI_UNIT = 1e6  # the dissertation's Ki is per microsecond
SURFACES = ("flat", "ramp", "square")


def experiment(
    preset: str, surface: str, *, kp=None, ki=None, estimator=None, dt=None, periods=None, start="rest"
) -> dict:
    """One run of a chapter-4 experiment: ``preset`` over the named calibration ``surface``
    (spanning the run), fixed base when ``kp``/``ki`` are None, else a PI loop with the
    dissertation's gains (Kp [-], Ki [1/us]). Returns plain arrays (time [us], heights [nm]) and
    the run's summary. ``start``: rest (as the dissertation) or free (engaged as an instrument
    is: the steady free oscillation, the lock-in already locked to it)."""
    pre = get_preset(preset)
    params = pre.params
    dt = pre.dt if dt is None else dt
    periods = pre.periods if periods is None else periods
    duration = periods / float(np.min(params.drive_frequency))
    smp = named_surface(surface, 1e-6, scan_speed=1e-6 / duration)
    if pre.name != "thesis-single":  # the dissertation's own runs keep its absolute b = 45 nm
        params = _with_base(params, pre.base_height + float(height(smp, jnp.asarray(smp.x_start))))
    control = spec = None
    if kp is not None:
        control, spec = make_control("pi", kp=kp, ki=ki * KI_UNIT, estimator=estimator or pre.estimator)
    records = int(min(4000, duration / dt))
    run = make_run(
        params,
        dt=dt,
        periods=periods,
        window=min(20.0, periods),
        impact=pre.impact,
        records=records,
        start=start,
        loop=spec,
    )
    res = simulate(params, smp, run, control=control)
    tr = res.trace
    t_us = np.arange(1, tr.base.shape[0] + 1) * run.record_every * dt / units.TIME
    # per-record harmonics need records of whole periods of the slowest tone: a second run with
    # one record per 2 periods (same dynamics, coarser trace)
    coarse = make_run(
        params,
        dt=dt,
        periods=periods,
        window=min(20.0, periods),
        impact=pre.impact,
        records=max(1, int(periods / 2)),
        start=start,
        loop=spec,
        chunk=int(round(2.0 / float(np.min(params.drive_frequency)) / dt)),
    )
    res_c = simulate(params, smp, coarse, control=control)
    amp, _ = record_tones(res_c, params)
    t_tone = np.arange(1, amp.shape[0] + 1) * coarse.record_every * dt / units.TIME
    setpoint = 0.9 * float(np.asarray(params.drive_amplitude)[0]) / units.LENGTH
    times, _ = impact_list(res, run)
    s = summary(res, params, run, control=control)
    return {
        "t_us": t_us,
        "tip_nm": np.asarray(tr.base + tr.deflection, dtype=float),
        "sigma_nm": np.asarray(tr.sample, dtype=float),
        "base_nm": np.asarray(tr.base, dtype=float),
        "error_nm": setpoint - np.asarray(tr.estimate, dtype=float) if spec is not None else None,
        "tone_amplitude_nm": np.asarray(amp, dtype=float),
        "tone_t_us": t_tone,
        "impacts_us": times / units.TIME,
        "summary": s,
        "label": f"{preset}{'' if spec is None else f', {spec.estimator} PI'}",
    }


def _with_base(params, base):
    import dataclasses

    return dataclasses.replace(params, base=base)


def _trajectory(ax, e, title):
    ax.plot(e["t_us"], e["tip_nm"], lw=0.5, color="tab:blue", label="tip b + z")
    ax.plot(e["t_us"], e["sigma_nm"], lw=1.2, color="k", label="sample")
    if e["error_nm"] is not None:
        ax.plot(e["t_us"], e["base_nm"], lw=1.0, color="tab:green", label="base b")
    if e["impacts_us"].size:
        ti = e["impacts_us"]
        ax.plot(ti, np.interp(ti, e["t_us"], e["sigma_nm"]), "o", mfc="none", color="tab:red", ms=3, label="impacts")
    ax.set_title(title, fontsize=9)
    ax.set_ylabel("height [nm]")


def _error(ax, e, title):
    ax.plot(e["t_us"], e["error_nm"], lw=0.7, color="tab:purple")
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_title(title, fontsize=9)
    ax.set_ylabel("e_A = A_r - A [nm]")


def _tone(ax, e, k, title):
    ax.plot(e["tone_t_us"], e["tone_amplitude_nm"][:, k], lw=0.8, color="tab:orange")
    ax.set_title(title, fontsize=9)
    ax.set_ylabel(f"A_{k + 1} per record [nm]")


def _numbers(e):
    s = e["summary"]
    out = {"amplitude_nm": s["amplitude_nm"], "impacts": s["impacts_total"], "label": e["label"]}
    if e["error_nm"] is not None:
        err = e["error_nm"]
        out |= {
            "final_error_nm": float(np.mean(err[-max(1, err.size // 20) :])),
            "max_abs_error_nm": float(np.max(np.abs(err))),
            "topography_rmse_nm": s["topography_rmse_nm"],
            "probe_loss_fraction": s["probe_loss_fraction"],
        }
    return out


# the same experiment with the instrument's lock-in loop: tapping (resonant drive, 8 ns steps,
# validated against 1 ns), or the bimodal cantilever with a lock-in on mode 1
_TAPPING = dict(preset="tapping", dt=8e-9, start="free")


def _validation(surface):
    def build(axes):
        a, b = experiment("thesis-single", surface), experiment(surface=surface, **_TAPPING)
        _trajectory(axes[0][0], a, f"thesis-single, fixed base, {surface}")
        _trajectory(axes[0][1], b, f"tapping, fixed base, {surface}")
        return {"thesis": _numbers(a), "instrument": _numbers(b)}

    return 1, build


def _errors(kp, ki, surfaces, trajectories=False):
    def build(axes):
        out = {}
        for i, s in enumerate(surfaces):
            a = experiment("thesis-single", s, kp=kp, ki=ki)
            b = experiment(surface=s, kp=kp, ki=ki, estimator="lockin", **_TAPPING)
            row = 2 * i if trajectories else i
            if trajectories:
                _trajectory(axes[row][0], a, f"thesis-single, ideal PI, {s}")
                _trajectory(axes[row][1], b, f"tapping, lock-in PI, {s}")
                row += 1
            _error(axes[row][0], a, f"ideal estimator, {s}: Kp {kp}, Ki {ki} /us")
            _error(axes[row][1], b, f"lock-in estimator, {s}: Kp {kp}, Ki {ki} /us")
            out[s] = {"thesis": _numbers(a), "instrument": _numbers(b)}
        return out

    return (2 if trajectories else 1) * len(surfaces), build


def _bimodal_free(k):
    def build(axes):
        out = {}
        for i, s in enumerate(SURFACES):
            e = experiment("thesis-bimodal", s)
            _trajectory(axes[i][0], e, f"thesis-bimodal, fixed base, {s}")
            _tone(axes[i][1], e, k, f"mode {k + 1}: first harmonic at f_{k + 1} per record, {s}")
            out[s] = _numbers(e) | {"tone_amplitude_end_nm": float(e["tone_amplitude_nm"][-1, k])}
        return out

    return len(SURFACES), build


def _bimodal_loop(ki):
    def build(axes):
        a = experiment("thesis-bimodal", "flat", kp=0.5, ki=ki, estimator="ideal")
        b = experiment("thesis-bimodal", "flat", kp=0.5, ki=ki, estimator="lockin", start="free")
        for col, e, name in ((0, a, "ideal"), (1, b, "lock-in (mode 1)")):
            _trajectory(axes[0][col], e, f"thesis-bimodal, {name} PI Ki {ki} /us, flat")
            _tone(axes[1][col], e, 0, "mode 1 amplitude per record")
            _tone(axes[2][col], e, 1, "mode 2 amplitude per record")
            _error(axes[3][col], e, "mode-1 amplitude error")
        return {"thesis": _numbers(a), "instrument": _numbers(b)}

    return 4, build


FIGURES = {
    "fig4_1": ("Model validation, flat surface", _validation("flat")),
    "fig4_2": ("Model validation, ramp surface", _validation("ramp")),
    "fig4_3": ("Model validation, square-wave surface", _validation("square")),
    "fig4_4": ("Error response, Kp = 0.5, Ki = 8.5, Kd = 0", _errors(0.5, 8.5, SURFACES)),
    "fig4_5": ("Bimodal, stationary base: first mode", _bimodal_free(0)),
    "fig4_6": ("Bimodal, stationary base: second mode", _bimodal_free(1)),
    "fig4_7": ("Bimodal PID, Kp = 0.5, Ki = 8.5", _bimodal_loop(8.5)),
    "fig4_8": ("Bimodal PID, Kp = 0.5, Ki = 250", _bimodal_loop(250.0)),
    "fig4_9": ("Monomodal ramp and square wave, Kp = 0.5, Ki = 8.5", _errors(0.5, 8.5, ("ramp", "square"), True)),
    "fig4_10": ("Square wave, Kp = 0.5, Ki = 3.5", _errors(0.5, 3.5, ("square",), True)),
    "fig4_11": ("Square wave, Kp = 0.5, Ki = 0.5", _errors(0.5, 0.5, ("square",), True)),
}


def reproduce(out_dir: str, *, figures=None, progress=None, provenance: dict | None = None) -> dict:
    """Write every chapter-4 figure (or the names in ``figures``) as ``out_dir/NAME.png`` and
    their numbers into ``out_dir/figures.json`` (``{"provenance": ..., "figures": {NAME: ...}}``),
    rewritten atomically after each figure; returns the numbers. A figure whose PNG and numbers
    are already there is not recomputed, so a rerun after an interruption finishes the rest.
    ``progress``: a bar (``update(1)`` per figure, see `afmjax.progress.bar`) or None."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .errors import ParameterError
    from .interrupt import saving, write_atomic

    names = list(FIGURES) if figures is None else list(figures)
    unknown = [n for n in names if n not in FIGURES]
    if unknown:
        raise ParameterError("figures", unknown, f"names among {', '.join(FIGURES)}")
    os.makedirs(out_dir, exist_ok=True)
    index = os.path.join(out_dir, "figures.json")
    done = {}
    if os.path.exists(index):
        with open(index) as fh:
            done = {
                n: v
                for n, v in json.load(fh).get("figures", {}).items()
                if os.path.exists(os.path.join(out_dir, f"{n}.png"))
            }
    numbers = {n: done[n] for n in names if n in done}
    if progress is not None:
        progress.update(len(numbers))
    for name in names:
        if name in numbers:
            continue
        saving(f"{len(done)} figures finished in {out_dir} (figures.json); the same command finishes the rest")
        title, (rows, build) = FIGURES[name]
        fig, axes = plt.subplots(rows, 2, figsize=(11, 2.6 * rows + 0.6), squeeze=False, constrained_layout=True)
        numbers[name] = build(axes)
        for ax in axes[-1]:
            ax.set_xlabel("time [us]")
        if axes[0][0].get_legend_handles_labels()[0]:
            axes[0][0].legend(fontsize=7, loc="best")
        number = name[3:].replace("_", ".")
        fig.suptitle(f"Figure {number}: {title} (left: as in the dissertation; right: instrument-like)")
        png = os.path.join(out_dir, f"{name}.png")
        stamp = {"afmjax provenance": json.dumps(provenance or {}, default=str)}  # a PNG text chunk
        write_atomic(png, lambda path, fig=fig, stamp=stamp: fig.savefig(path, dpi=110, format="png", metadata=stamp))
        plt.close(fig)
        done[name] = numbers[name]
        record = {"provenance": provenance or {}, "figures": done}
        text = json.dumps(record, indent=1, default=lambda x: float(x) if math.isfinite(float(x)) else None)
        write_atomic(index, text.encode())
        saving(f"{len(done)} figures finished in {out_dir} (figures.json); the same command finishes the rest")
        if progress is not None:
            progress.update(1)
    return numbers
