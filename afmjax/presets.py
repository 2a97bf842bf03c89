"""Named parameter sets with their default run settings."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .errors import ParameterError
from .params import Params, validate_params

__all__ = ["Preset", "PRESETS", "get_preset", "preset_names", "place_base"]


class Preset(NamedTuple):
    """A parameter set plus the run settings it is meant for.

    ``dt`` [s] time step; ``periods`` run length in periods of the lowest drive tone;
    ``surface`` default named surface; ``impact`` 'reset' or 'none'; ``base_height`` [m]: the
    height of the cantilever base above the surface under the tip at the start, what the command
    line's ``--base-nm`` sets (`place_base` turns it into the absolute ``Params.base``);
    ``estimator`` the amplitude estimator a feedback loop uses by default.

    ``params.base`` is the absolute base height over a surface at 0 (the frame of the physics).
    """

    name: str
    description: str
    params: Params
    dt: float
    periods: float
    surface: str
    impact: str
    base_height: float
    estimator: str = "lockin"


# Table 4.1: m, c, k given; w1 = sqrt(k/m), Q = m w1 / c (= 100.0; the table's "k/w^2" is a misprint).
_M1 = 1.3098e-11
_C1 = 2.3455e-7
_K1 = 42.0
_W1 = math.sqrt(_K1 / _M1)
_F1 = _W1 / (2 * math.pi)
_Q1 = _M1 * _W1 / _C1
_AF = 50e-9

_TIP_SAMPLE = dict(H=1.4e-19, R=2e-9, a0=0.42e-9, E_tip=1.65e11, nu_tip=0.27, E_sample=1.65e11, nu_sample=0.27)


def _single(drive_hz: float) -> Params:
    return Params(
        k=np.array([_K1]),
        f=np.array([_F1]),
        Q=np.array([_Q1]),
        drive_frequency=np.array([drive_hz]),
        drive_amplitude=np.array([_AF]),
        drive_phase=np.array([0.0]),
        restitution=0.9,
        contact_time=20e-9,
        base=0.9 * _AF,
        **_TIP_SAMPLE,
    )


def _bimodal() -> Params:
    f = np.array([48.913e3, 306.194e3])
    return Params(
        k=np.array([0.9, 35.2]),
        f=f,
        Q=np.array([255.0, 1000.0]),
        drive_frequency=f.copy(),
        drive_amplitude=np.array([10e-9, 1e-9]),
        drive_phase=np.array([math.pi / 2, math.pi / 2]),  # cos drive, eq. 3.5
        restitution=0.9,
        contact_time=20e-9,
        base=9e-9,
        **_TIP_SAMPLE,
    )


PRESETS = {
    p.name: p
    for p in (
        Preset(
            "thesis-single",
            "Table 4.1 as run in section 4.1: 100 kHz drive (below the 285 kHz resonance), "
            "A_f = 50 nm, base 39 nm above the 6 nm flat (b = A_r = 45 nm), 100 us, r = 0.9",
            validate_params(_single(1e5)),
            1e-9,
            10.0,
            "flat",
            "reset",
            39e-9,
            "ideal",
        ),
        Preset(
            "tapping",
            "Table 4.1 cantilever driven at resonance (285 kHz), A_f = 50 nm, base 0.9 A_f above "
            "the surface; amplitude time constant 2Q/w1 = 112 us",
            validate_params(_single(_F1)),
            1e-9,
            200.0,
            "flat",
            "reset",
            0.9 * _AF,
        ),
        Preset(
            "thesis-bimodal",
            "Table 4.2 bimodal cantilever (48.9 kHz + 306.2 kHz, cosine drives, A01 = 10 nm, "
            "A02 = 1 nm) with Table 4.1 tip-sample values; forces only (no impact law)",
            validate_params(_bimodal()),
            2e-9,
            100.0,
            "flat",
            "none",
            9e-9,
        ),
    )
}


def place_base(params: Params, surface, height: float) -> Params:
    """``params`` with the base ``height`` [m] above ``surface`` under the tip at the start of
    its scan (the meaning of base height everywhere in the command line). A base below the
    surface (``height`` < 0) starts with the tip inside the sample."""
    import dataclasses

    from .surfaces import height as sample_height

    if not math.isfinite(height):
        raise ParameterError("base height", height, "a finite height in m")
    sigma0 = float(np.asarray(sample_height(surface, surface.x_start)))
    return dataclasses.replace(params, base=float(height) + sigma0)


def preset_names() -> tuple[str, ...]:
    return tuple(PRESETS)


def get_preset(name: str) -> Preset:
    """The preset called ``name``; `ParameterError` lists the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ParameterError("preset", name, f"one of {', '.join(PRESETS)}") from None
