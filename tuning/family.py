"""A family of calibration specimens: every run its own draw of heights, pitch, edges, drift and speed.

Three calibration lines at one speed are one point of what a user scans; a loop tuned on them
holds there and, measured, not much beyond (held out 0.24-0.76x ZN-PI over five seeds of one
command). A `Family` states ranges instead: a factor on every shape's height, one on the square
and sine pitch, the edge width as a fraction of the pitch, the features' drift from one line to
the next (a fraction of the line, either way), a factor on the scan speed and how much the
features' heights change from one line to the next (``jitter``: each line's heights times its own
factor in 1 +- j, j drawn per run; particles, which every line crosses at another chord, change
so; off by default) and a change of specimen within the run (``surge``: the later half of its
lines times a factor drawn per run, as a scan goes from a flat onto tall features, which a loop
that retunes itself must notice; ``scatter``: the later half's lines unlike one another, each
times its own factor in 1 +- s, as a scan goes from repeating features onto particles; both off
by default). `draw_surfaces`
gives every run of a replicated problem (`tuning.problem.replicate`) its own draw, keyed by the
run's stream exactly as its noise is: every gain set meets the same draws (common random
numbers), and the judging, selecting and fresh runs, which sit on disjoint streams, meet
disjoint draws. The selection is so on a sample of the family and the final pick on another
(`tuning.finalist`), the judging on a third.

A run lasts the problem's periods whatever its speed (one compiled program serves every draw):
a faster draw covers more of the specimen in that time, its features at the same places, the
square continuing over the longer line. Heights and pitches are log-uniform over their ranges,
edges and drift uniform. The default ranges span a realistic scan about the problem's shapes
and stop short of the held-out conditions (`tuning.problem.held_out_problem`: twice the speed,
a square 1.6x as high at 0.7x the pitch), which stay outside them on every axis they move.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import afmjax as aj

from .calibration import SINE_POINTS, TABLE, pad_table, shape_sizes

__all__ = ["Family", "FAMILY_AXES", "draw_factors", "draw_surfaces", "family_dict", "parse_family", "check_family"]

NM, UM = 1e-9, 1e-6
FAMILY_AXES = ("height", "pitch", "edge", "drift", "speed", "jitter", "surge", "scatter")
_LOG_AXES = ("height", "pitch", "speed", "surge")  # factors, drawn log-uniform
_TAG = 0x46414D  # the draws' own stream, apart from the noise's under the same seed


@dataclasses.dataclass(frozen=True)
class Family:
    """Ranges (low, high) the runs' specimens are drawn from: ``height`` a factor on every shape's
    height, ``pitch`` a factor on the square's and sine's pitch, ``edge`` the square's edge width
    (and the step's) as a fraction of the pitch, ``drift`` the features' move from one line to the
    next as a fraction of the line (its sign drawn too), ``speed`` a factor on the scan speed. The
    defaults: 0.6-1.3x the heights, 0.8-1.25x the pitch, edges 0.5-3 % of it, 0-1 % of the line per
    line, 0.7-1.5x the speed (the envelope's corner, 1.5x faster over features 1.3x higher, is
    the family's far corner; held out lie beyond it); ``jitter`` j: every line's heights times
    its own factor drawn uniformly in [1 - j, 1 + j] (default 0: lines alike but for the drift);
    ``surge``: the heights of the run's later half of lines (from line ``lines // 2`` on) times a
    factor drawn log-uniform over it, one per run (default 1: the same specimen throughout);
    ``scatter`` s: the heights of each of those later lines times its own factor uniform in
    [1 - s, 1 + s], s drawn per run (default 0: the later lines alike), on top of the jitter and
    the surge: the specimen's lines stop repeating within the run."""

    height: tuple = (0.6, 1.3)
    pitch: tuple = (0.8, 1.25)
    edge: tuple = (0.005, 0.03)
    drift: tuple = (0.0, 0.01)
    speed: tuple = (0.7, 1.5)
    jitter: tuple = (0.0, 0.0)
    surge: tuple = (1.0, 1.0)
    scatter: tuple = (0.0, 0.0)


# per axis (lowest, highest, the lowest allowed itself, what the values are)
_LIMITS = {
    "height": (0.0, 10.0, False, "factors"),
    "pitch": (0.2, 5.0, True, "factors"),
    "edge": (0.0, 0.2, False, "fractions of the pitch"),
    "drift": (0.0, 0.05, True, "fractions of the line"),
    "speed": (0.2, 5.0, True, "factors"),
    "jitter": (0.0, 0.9, True, "fractions of the height"),
    "surge": (0.1, 10.0, True, "factors"),
    "scatter": (0.0, 0.9, True, "fractions of the height"),
}


def _allowed(axis: str) -> str:
    lo, hi, closed, what = _LIMITS[axis]
    return f"{what} {lo:g} {'<=' if closed else '<'} LOW <= HIGH <= {hi:g}"


def check_family(family: Family) -> Family:
    """``family`` if every range is (low, high) within its axis's limits; else
    `afmjax.ParameterError` naming the axis."""
    if not isinstance(family, Family):
        raise aj.ParameterError("family", type(family).__name__, "tuning.Family (or None: off)")
    for axis in FAMILY_AXES:
        rng = getattr(family, axis)
        lo_lim, hi_lim, closed, _ = _LIMITS[axis]
        ok = isinstance(rng, tuple) and len(rng) == 2 and all(isinstance(v, (int, float)) for v in rng)
        ok = ok and all(np.isfinite(v) for v in rng) and rng[0] <= rng[1] <= hi_lim
        ok = ok and (rng[0] >= lo_lim if closed else rng[0] > lo_lim)
        if not ok:
            raise aj.ParameterError(f"family {axis}", rng, _allowed(axis))
    return family


def parse_family(text: str, lines: int) -> Family | None:
    """``--family``: 'auto' (the default `Family` over several lines, off over one), 'off', or
    'AXIS=LOW:HIGH,...' over `FAMILY_AXES` (the axes not named keep the defaults; LOW alone: that
    value only)."""
    if text == "auto":
        return Family() if lines > 1 else None
    if text == "off":
        return None
    ranges = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        axis, _, span = item.partition("=")
        if axis not in FAMILY_AXES or not span:
            raise aj.ParameterError(
                "--family", item, f"auto, off or AXIS=LOW:HIGH with AXIS one of {', '.join(FAMILY_AXES)}"
            )
        try:
            values = tuple(float(v) for v in span.split(":"))
        except ValueError:
            raise aj.ParameterError("--family", item, f"{axis}=LOW:HIGH, numbers ({_allowed(axis)})") from None
        if len(values) not in (1, 2):
            raise aj.ParameterError("--family", item, f"{axis}=LOW:HIGH ({_allowed(axis)})")
        ranges[axis] = values if len(values) == 2 else values * 2
    try:
        return check_family(Family(**ranges))
    except aj.ParameterError as err:
        raise aj.ParameterError("--family", f"{err.name.split()[-1]}={err.value}", err.allowed) from None


def family_dict(family: Family | None) -> dict | None:
    """``family`` as plain values (JSON)."""
    return None if family is None else {axis: list(getattr(family, axis)) for axis in FAMILY_AXES}


def draw_factors(family: Family, seed: int, surface: int, stream: int) -> dict:
    """One run's draw {axis: value}: the run on stream ``stream`` of surface ``surface`` under
    ``seed`` (its own generator, so a run's draw is the same in any batch it is part of)."""
    rng = np.random.default_rng([_TAG, int(seed), int(surface), int(stream)])
    out = {}
    for axis in FAMILY_AXES[:5]:  # the axes after these are drawn after the rest: those stay as they were
        lo, hi = getattr(family, axis)
        u = rng.random()
        out[axis] = (
            float(np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo)))) if axis in _LOG_AXES else lo + u * (hi - lo)
        )
    out["drift"] *= 1.0 if rng.random() < 0.5 else -1.0
    lo, hi = family.jitter
    out["jitter"] = lo + rng.random() * (hi - lo) if hi > 0 else 0.0
    lo, hi = family.surge
    out["surge"] = float(np.exp(np.log(lo) + rng.random() * (np.log(hi) - np.log(lo)))) if (lo, hi) != (1, 1) else 1.0
    lo, hi = family.scatter
    out["scatter"] = lo + rng.random() * (hi - lo) if hi > 0 else 0.0
    return out


def line_factors(family: Family, draw: dict, seed: int, surface: int, stream: int, lines: int) -> np.ndarray:
    """Each of ``lines`` lines' height factor in the run ``draw`` (`draw_factors`): 1 +- its
    jitter, uniform, from the run's own generator, times its surge and 1 +- its scatter from
    line ``lines // 2`` on (all ones without any)."""
    late = np.arange(lines) >= lines // 2
    factors = np.where(late, draw.get("surge", 1.0), 1.0)
    if draw["jitter"] != 0:
        rng = np.random.default_rng([_TAG, int(seed), int(surface), int(stream), lines])
        factors = (1.0 + draw["jitter"] * (2.0 * rng.random(lines) - 1.0)) * factors
    if draw.get("scatter", 0.0) != 0:  # a generator of its own: the jitter's lines stay as they were
        rng = np.random.default_rng([_TAG, int(seed), int(surface), int(stream), lines, 1])
        factors = np.where(late, 1.0 + draw["scatter"] * (2.0 * rng.random(lines) - 1.0), 1.0) * factors
    return factors


def _points(name: str, h: float, p: float, edge: float, line: float, covered: float):
    """(x, z) [m] of one drawn profile: features at their places on the nominal ``line``, periodic
    shapes continued over the ``covered`` one (longer for a faster draw)."""
    end = max(line, covered)
    if name == "flat":
        return [0.0, end], [0.0, 0.0]
    if name == "ramp":
        return [0.0, 0.2 * line, 0.8 * line, end], [0.0, 0.0, h, h]
    if name == "step":
        x0 = 0.25 * line
        return [0.0, x0, x0 + edge * p, end], [0.0, 0.0, h, h]
    if name == "square":
        e = edge * p
        count = max(int(np.floor((0.9 * covered - 0.1 * line - p / 2 - e) / p)) + 1, 1)
        x, z = [0.0], [0.0]
        for k in range(count):
            x0 = 0.1 * line + k * p
            x += [x0, x0 + e, x0 + p / 2, x0 + p / 2 + e]
            z += [0.0, h, h, 0.0]
        return (x + [end], z + [0.0]) if end > x[-1] else (x, z)
    count = max(int(np.floor((0.9 * covered - 0.1 * line) / p)), 1)  # sine
    u = np.linspace(0.0, count, count * SINE_POINTS + 1)
    x = [0.0, *(0.1 * line + u * p)]
    z = [0.0, *(0.5 * h * (1.0 - np.cos(2 * np.pi * u)))]
    return (x + [end], z + [z[-1]]) if end > x[-1] else (x, z)


def table_size(family: Family, specs, line: float) -> int:
    """The table length every draw of ``specs`` is padded to: the longest at the family's
    fastest speed and finest pitch (one size for every batch, so that they share programs)."""
    worst = []
    for spec in specs:
        name, h, p = shape_sizes(spec, line)
        x, _ = _points(name, h, p * family.pitch[0], family.edge[0], line, line * family.speed[1])
        worst.append(len(x))
    return max([TABLE, *worst])


def draw_surfaces(problem, line: float, scan_speed: float, *, seed: int, streams) -> list:
    """Per surface of ``problem`` (calibration specs) and per stream in ``streams``, the drawn
    run's surface (`draw_factors` of ``problem.family``): a profile scanned at its drawn speed
    (``scan_speed`` [m/s] times the factor) over the nominal ``line`` [m], and over several lines
    (``problem.lines``) a block of them, line k's features moved k x the drawn drift. Returns a
    list per surface of one `afmjax.Surface` per stream, all of one table length."""
    family = problem.family
    size = table_size(family, problem.surfaces, line)
    out = []
    for s, spec in enumerate(problem.surfaces):
        name, height, pitch = shape_sizes(spec, line)
        row = []
        for stream in streams:
            f = draw_factors(family, seed, s, stream)
            speed = scan_speed * f["speed"]
            x, z = _points(name, height * f["height"], pitch * f["pitch"], f["edge"], line, line * f["speed"])
            one = aj.profile(*pad_table(x, z, size, max(line, line * f["speed"])), scan_speed=speed)
            if problem.lines > 1:
                shifts = -f["drift"] * line * np.arange(problem.lines)
                scale = line_factors(family, f, seed, s, stream, problem.lines)
                one = aj.surfaces.stack(
                    [
                        dataclasses.replace(one, x_start=float(x0), table_h=one.table_h * float(c))
                        if c != 1
                        else dataclasses.replace(one, x_start=float(x0))
                        for x0, c in zip(shifts, scale, strict=True)
                    ]
                )
            row.append(one)
        out.append(row)
    return out
