"""Observables of a run, from the window reductions of a `Result`.

`tone_lockin` and `mode_lockin` are jax functions (usable under `grad`/`vmap`) in internal
units; `summary` converts everything to SI-named plain Python values for reports and JSON.
First harmonics follow this sign convention: a response A sin(w t + psi + phi) to
the drive sin(w t + psi) has phase phi (-90 deg at resonance, free).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import units
from .params import Params
from .reductions import Acc, LoopSums, Window
from .result import Result
from .run import Run
from .simulation import check_finite

__all__ = [
    "tone_lockin",
    "mode_lockin",
    "record_tones",
    "half_peak_to_peak",
    "mean_deflection",
    "summary",
    "check_finite",
    "impact_list",
]


def _window(result: Result, params: Params) -> Window:
    return result.window(params.n_modes, params.n_tones)


def _harmonic(s, c, count):
    X = 2.0 * s / count  # A cos(phi)
    Y = 2.0 * c / count  # A sin(phi)
    return jnp.hypot(X, Y), jnp.arctan2(Y, X)


def tone_lockin(result: Result, params: Params):
    """First harmonic of the tip deflection at every tone: (amplitude [nm], phase [rad]), (K,)."""
    w = _window(result, params)
    return _harmonic(w.tone_sin, w.tone_cos, w.tone_count)


def mode_lockin(result: Result, params: Params):
    """First harmonic of each modal coordinate at its own tone: (amplitude [nm], phase [rad]), (N,)."""
    w = _window(result, params)
    count = w.tone_count[Acc(params.n_modes, params.n_tones).own_tones()]
    return _harmonic(w.mode_sin, w.mode_cos, count)


def record_tones(result: Result, params: Params):
    """Per trace record, the deflection's first harmonic at each tone (a lock-in whose window is
    the record): (amplitude [nm], phase [rad]), each (records, K). Bimodal imaging reads mode 2's
    amplitude and phase here as its material channels."""
    h = jnp.asarray(result.trace.harmonics)
    return jnp.hypot(h[..., 0], h[..., 1]), jnp.arctan2(h[..., 1], h[..., 0])


def half_peak_to_peak(result: Result, params: Params):
    """Half the peak-to-peak tip deflection in the window [nm]."""
    w = _window(result, params)
    return 0.5 * (w.max_z - w.min_z)


def mean_deflection(result: Result, params: Params):
    """Mean tip deflection in the window [nm]."""
    w = _window(result, params)
    return w.sum_z / w.count


def impact_list(result: Result, run: Run):
    """First impacts as (times [s], approach speeds [m/s]) numpy arrays."""
    n = min(int(np.asarray(result.counters)[1]), result.impacts.shape[0])
    ib = np.asarray(result.impacts, dtype=float)[:n]
    return (ib[:, 0] + ib[:, 1]) * run.dt, ib[:, 2] * units.VELOCITY


def summary(result: Result, params: Params, run: Run, *, control=None) -> dict:
    """Every window observable in SI-named units (plain floats and lists).

    Energies are per period of the lowest drive tone; ``dissipated_energy_aJ_per_period`` is the
    work done by the tip-sample interaction (forces and impact impulses) on the cantilever,
    negated; ``mode_energy_transfer_aJ_per_period`` is eq. 2.5 per mode (positive: energy
    leaving the mode), with each mode's own balance terms ``mode_drive_work_aJ_per_period``,
    ``mode_damping_loss_aJ_per_period`` and ``mode_energy_change_aJ`` (over the window);
    ``virial_aJ`` the time average of F_ts z. With a feedback loop, its
    metrics follow; pass its ``control`` to get ``settling_time_s`` too.
    """
    check_finite(result, run)
    w = jax.tree.map(lambda x: np.asarray(x, dtype=float), _window(result, params))
    g = lambda name: float(getattr(w, name))  # noqa: E731
    dt_us = run.dt / units.TIME
    count = g("count")
    window_us = count * dt_us
    f_low = float(np.min(params.drive_frequency))
    periods = window_us * units.TIME * f_low
    amp, ph = (np.asarray(x, dtype=float) for x in tone_lockin(result, params))
    mamp, mph = (np.asarray(x, dtype=float) for x in mode_lockin(result, params))
    impacts = g("impacts")
    y = np.asarray(result.state, dtype=float)
    N = params.n_modes
    times, speeds = impact_list(result, run)
    loop = _loop_summary(w.loop, y, result, params, run, count, control) if w.loop is not None else {}
    return loop | {
        "dt_s": run.dt,
        "steps": run.n_steps,
        "window_periods": periods,
        "amplitude_nm": 0.5 * (g("max_z") - g("min_z")),
        "tones": [
            {
                "frequency_hz": float(params.drive_frequency[k]),
                "amplitude_nm": float(amp[k]),
                "phase_deg": math.degrees(float(ph[k])),
            }
            for k in range(params.n_tones)
        ],
        "modes": [{"amplitude_nm": float(mamp[i]), "phase_deg": math.degrees(float(mph[i]))} for i in range(N)],
        "mean_deflection_nm": g("sum_z") / count,
        "min_distance_nm": g("min_l"),
        "peak_force_nN": g("max_force"),
        "impacts_per_period": impacts / periods,
        "impact_speed_mean_m_s": (g("sum_speed") / impacts * units.VELOCITY) if impacts else 0.0,
        "dissipated_energy_aJ_per_period": g("dissipated") / periods,
        "mode_energy_transfer_aJ_per_period": [float(x) / periods for x in w.transfer],
        "mode_drive_work_aJ_per_period": [float(x) / periods for x in w.mode_drive],
        "mode_damping_loss_aJ_per_period": [float(x) / periods for x in w.mode_damping],
        "mode_energy_change_aJ": [float(x) for x in w.mode_energy],
        "virial_aJ": g("virial") / window_us,
        "drive_work_aJ_per_period": g("drive_work") / periods,
        "damping_loss_aJ_per_period": g("damping_loss") / periods,
        "energy_change_aJ": g("energy_end") - g("energy_start"),
        "impacts_total": int(np.asarray(result.counters)[1]),
        "first_impacts": {"time_s": times.tolist(), "speed_m_s": speeds.tolist()},
    }


def _loop_summary(m: LoopSums, y, result: Result, params: Params, run: Run, count, control) -> dict:
    """Closed-loop metrics over the window, SI-named (ISE in nm^2 s, IAE in nm s, ITAE in nm s^2
    with t from the start of the run)."""
    from .integrator import Layout
    from .loop import loop_amplitude

    fixed = Layout(params.n_modes, params.n_tones)
    layout = Layout(params.n_modes, params.n_tones, y.shape[0] - fixed.size)
    ctrl = y[layout.loop]
    amplitude = float(loop_amplitude(run.loop, jnp.asarray(ctrl), jnp.asarray(y[layout.sigma])))
    out = {}
    if control is not None:
        # last trace record at which the estimate was more than 2 % of A_r off the set-point
        setpoint = float(control.setpoint) * float(np.asarray(params.drive_amplitude)[0]) / units.LENGTH
        off = np.abs(np.asarray(result.trace.estimate, dtype=float) - setpoint) > 0.02 * setpoint
        last = np.nonzero(off)[0]
        out["settling_time_s"] = float((last[-1] + 1) * run.record_every * run.dt) if last.size else 0.0
    return out | {
        "base_final_nm": float(ctrl[0]),
        "amplitude_estimate_final_nm": amplitude,
        "amplitude_error_ise_nm2_s": float(m.ise) * units.TIME,
        "amplitude_error_iae_nm_s": float(m.iae) * units.TIME,
        "amplitude_error_itae_nm_s2": float(m.itae) * units.TIME**2,
        "topography_rmse_nm": math.sqrt(float(m.topo_sq) / count),
        "topography_mean_error_nm": float(m.topo_sum) / count,
        "probe_loss_fraction": float(m.probe_lost) / count,
    }
