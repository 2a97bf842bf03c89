"""Calibration surfaces of a tuning problem: the shapes an instrument is checked on, at the user's sizes.

A surface is named by a spec: ``flat``; ``ramp`` or ``ramp:HEIGHT_NM`` (a rise over the middle
60 % of the line); ``square`` or ``square:HEIGHT_NM,PITCH_UM`` (a square wave from 10 % of the
line in, edges 1 % of the pitch); ``step`` or ``step:HEIGHT_NM`` (a sharp step at a quarter);
``sine`` or ``sine:HEIGHT_NM,PITCH_UM`` (peak to peak, from 10 % in); ``profile:FILE.csv`` (two
columns x_m,h_m, `afmjax.surfaces.read_profile`). Without sizes a shape takes the defaults the
tuning problem has always had (5 nm features, a 10 nm ramp, a square wave of two periods over
the line). Every surface is a piecewise-linear profile padded to one table length, so that all
of a problem's surfaces stack under one `vmap`.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

import afmjax as aj

__all__ = [
    "CALIBRATION",
    "SIZES",
    "calibration_surface",
    "calibration_surfaces",
    "surface_label",
    "parse_spec",
    "is_block",
]

NM, UM = 1e-9, 1e-6
CALIBRATION = ("flat", "ramp", "square", "step", "sine", "profile")
SIZES = {"flat": 0, "ramp": 1, "square": 2, "step": 1, "sine": 2}  # how many sizes each shape takes
_USAGE = (
    "flat, ramp[:HEIGHT_NM], square[:HEIGHT_NM,PITCH_UM], step[:HEIGHT_NM], sine[:HEIGHT_NM,PITCH_UM] or "
    "profile:FILE.csv"
)
TABLE = 16  # the calibration profiles' table length (short tables take the look-up's fast path)
SINE_POINTS = 16  # per period


def parse_spec(spec: str) -> tuple[str, tuple]:
    """(shape, arguments) of a surface spec; a bad spec raises `afmjax.ParameterError`."""
    if not isinstance(spec, str):
        raise aj.ParameterError("surfaces", spec, _USAGE)
    name, _, rest = spec.partition(":")
    if name == "profile":
        if not rest:
            raise aj.ParameterError("surfaces", spec, "profile:FILE.csv")
        return name, (rest,)
    if name not in SIZES:
        raise aj.ParameterError("surfaces", spec, _USAGE)
    if not rest:
        return name, ()
    try:
        values = tuple(float(v) for v in rest.split(","))
    except ValueError:
        raise aj.ParameterError("surfaces", spec, _USAGE) from None
    if len(values) != SIZES[name] or not all(np.isfinite(v) and v > 0 for v in values):
        raise aj.ParameterError("surfaces", spec, f"{_USAGE}, sizes > 0")
    return name, values


def shape_sizes(spec: str, length: float) -> tuple[str, float, float]:
    """(shape, height [m], pitch [m]) of a calibration ``spec`` on a line of ``length`` [m]: its
    sizes, or the defaults (5 nm features, a 10 nm ramp, a square of pitch ``length`` / 2, a sine
    of ``length`` / 4; a shape without a pitch gets ``length`` / 2). Not for ``profile`` specs."""
    name, args = parse_spec(spec)
    if name == "profile":
        raise aj.ParameterError("surfaces", spec, "a calibration shape (flat, ramp, square, step, sine)")
    height = args[0] * NM if args else {"flat": 0.0, "ramp": 10 * NM}.get(name, 5 * NM)
    pitch = args[1] * UM if len(args) > 1 else {"sine": length / 4}.get(name, length / 2)
    return name, height, pitch


def _points(spec: str, length: float):
    """The profile's (x [m], z [m]) over a line of ``length`` [m]."""
    name, args = parse_spec(spec)
    L = length
    if name == "profile":
        surface = aj.surfaces.read_profile(args[0], flag="--surfaces profile")
        return np.asarray(surface.table_x, float), np.asarray(surface.table_h, float)
    _, h, p = shape_sizes(spec, L)
    if name == "flat":
        return [0.0, L], [0.0, 0.0]
    if name == "ramp":
        return [0.0, 0.2 * L, 0.8 * L, L], [0.0, 0.0, h, h]
    if name == "step":
        return [0.0, 0.25 * L, 0.25 * L + 1e-3 * L, L], [0.0, 0.0, h, h]
    if name == "square":
        e = 0.01 * p
        count = int(np.floor((0.9 * L - p / 2 - e) / p)) + 1
        if count < 1:
            raise aj.ParameterError("surfaces", spec, f"a pitch of at most {1.8 * L / UM:.3g} um on this line")
        x, z = [0.0], [0.0]
        for k in range(count):
            x0 = 0.1 * L + k * p
            x += [x0, x0 + e, x0 + p / 2, x0 + p / 2 + e]
            z += [0.0, h, h, 0.0]
        return _closed(x, z, L)
    if name == "sine":
        count = int(np.floor(0.9 * L / p))
        if count < 1:
            raise aj.ParameterError("surfaces", spec, f"a pitch of at most {0.9 * L / UM:.3g} um on this line")
        u = np.linspace(0.0, count, count * SINE_POINTS + 1)
        return _closed([0.0, *(0.1 * L + u * p)], [0.0, *(0.5 * h * (1.0 - np.cos(2 * np.pi * u)))], L)
    raise AssertionError(name)  # every shape of `SIZES` is built above


def _closed(x, z, length):
    """The profile continued flat to the line's end (a point there unless it ends there already)."""
    return (x + [length], z + [z[-1]]) if length > x[-1] else (x, z)


def pad_table(x, z, size: int, length: float) -> aj.Surface:
    """The profile padded to ``size`` points by a constant continuation past its end."""
    x, z = np.asarray(x, float), np.asarray(z, float)
    pad = size - len(x)
    end = max(float(x[-1]), length)
    x = np.concatenate([x, end * (1.0 + np.arange(1, pad + 1) / pad)]) if pad else x
    z = np.concatenate([z, np.full(pad, z[-1])]) if pad else z
    return x, z


def calibration_surface(spec: str, length: float, scan_speed: float) -> aj.Surface:
    """The surface of ``spec`` over a line of ``length`` [m] scanned at ``scan_speed`` [m/s]."""
    x, z = _points(spec, length)
    x, z = pad_table(x, z, max(TABLE, len(x)), length)
    return aj.profile(x, z, scan_speed=scan_speed)


def is_block(surface) -> bool:
    """Whether ``surface`` is a block of lines (`afmjax.Surface` leaves with a leading line axis:
    `tuning.specimen`'s measured lines; inside a vmap over surfaces, one surface's)."""
    return isinstance(surface, aj.Surface) and np.ndim(surface.p) == 2


def calibration_surfaces(surfaces, length: float, scan_speed: float) -> list:
    """Every one of ``surfaces`` (specs, or `afmjax.Surface` profiles used as they are) as a
    profile of one table length, scanned at ``scan_speed`` [m/s] over ``length`` [m]."""
    if surfaces and all(is_block(s) for s in surfaces):
        # blocks of measured lines (`tuning.specimen`): one table size already, each line at the speed
        return [dataclasses.replace(s, scan_speed=np.full(np.shape(s.p)[0], float(scan_speed))) for s in surfaces]
    points = []
    for s in surfaces:
        if isinstance(s, aj.Surface):
            if s.kind != "profile":
                raise aj.ParameterError("surfaces", s.kind, "profile surfaces (afmjax.profile), which stack")
            points.append((np.asarray(s.table_x, float), np.asarray(s.table_h, float)))
        else:
            points.append(_points(s, length))
    size = max([TABLE] + [len(x) for x, _ in points])
    return [aj.profile(*pad_table(x, z, size, length), scan_speed=scan_speed) for x, z in points]


def surface_label(surface, index: int) -> str:
    """The name a surface goes by in tables and JSON: its spec, or for an `afmjax.Surface` value
    ``surfaceN:DIGEST`` (a digest of its profile, so that two different profiles differ)."""
    if isinstance(surface, str):
        return surface
    digest = hashlib.sha1(np.asarray(surface.table_x, float).tobytes() + np.asarray(surface.table_h, float).tobytes())
    return f"surface{index}:{digest.hexdigest()[:8]}"
