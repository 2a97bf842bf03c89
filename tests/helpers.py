"""Shared helpers for the tests (run settings reused so that compiled scans are shared)."""

import dataclasses

import numpy as np

import afmjax as aj


def run_summary(
    preset,
    *,
    base=None,
    periods,
    window=20,
    dt=None,
    mode="exact",
    impact=None,
    start="free",
    x64=False,
    surface=None,
    params=None,
    **kw,
):
    p = aj.get_preset(preset)
    params = params or p.params
    if base is not None:
        params = dataclasses.replace(params, base=base)
    run = aj.make_run(
        params,
        dt=dt or p.dt,
        periods=periods,
        window=window,
        mode=mode,
        impact=impact or p.impact,
        start=start,
        x64=x64,
        **kw,
    )
    res = aj.simulate(params, surface or aj.flat(0.0), run)
    return aj.summary(res, params, run), res, params, run


def linear_response(k, f, Q, drive_hz, force):
    """Complex steady-state amplitude of one mode to a force amplitude (independent formula)."""
    m = k / (2 * np.pi * f) ** 2
    w, wd = 2 * np.pi * f, 2 * np.pi * drive_hz
    return force / m / (w**2 - wd**2 + 1j * w * wd / Q)
