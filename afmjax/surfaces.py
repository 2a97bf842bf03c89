"""Sample surfaces: height (and optionally Young's modulus) as functions of lateral position.

A `Surface` is a pytree whose kind is static. The scan turns it into sigma(t) through
``x(t) = x_start + scan_speed * t``. Values are SI at the boundary; `to_internal` rescales
lengths to nm, speeds to nm/us and moduli to GPa for the scan (heights are linear in the
length unit, so one height function serves both).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from . import units
from .errors import ParameterError

__all__ = [
    "Surface",
    "SURFACE_KINDS",
    "NAMED_SURFACES",
    "flat",
    "ramp",
    "step",
    "square",
    "sinusoid",
    "profile",
    "read_profile",
    "named_surface",
    "with_material",
    "to_internal",
    "height",
    "height_and_slope",
    "interp",
    "modulus",
    "position",
    "stack",
]

SURFACE_KINDS = ("flat", "ramp", "step", "square", "sinusoid", "profile")
NAMED_SURFACES = ("flat", "zero", "ramp", "square", "step", "sine")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Surface:
    """Height profile h(x) plus scan kinematics.

    ``p``: shape-(5,) kind parameters (see the constructors), ``table_x``/``table_h``: sampled
    profile (kind 'profile'), ``scan_speed`` [m/s], ``x_start`` [m], ``material_x`` /
    ``material_E``: optional sampled sample modulus E_s(x) [m, Pa] (``has_material`` static);
    ``uniform`` / ``material_uniform`` (static): the table's positions are evenly spaced and
    longer than a select chain, so `interp` finds a segment by one multiply (set by `profile`
    and `with_material` from the positions given).
    """

    p: np.ndarray
    table_x: np.ndarray
    table_h: np.ndarray
    scan_speed: float
    x_start: float
    material_x: np.ndarray
    material_E: np.ndarray
    kind: str = dataclasses.field(default="flat", metadata=dict(static=True))
    has_material: bool = dataclasses.field(default=False, metadata=dict(static=True))
    uniform: bool = dataclasses.field(default=False, metadata=dict(static=True))
    material_uniform: bool = dataclasses.field(default=False, metadata=dict(static=True))


# evenly spaced to this relative tolerance: np.linspace's positions differ from an exact grid
# by a few ulps, an image line's pixels not at all
_UNIFORM_RTOL = 1e-9


def _is_uniform(x) -> bool:
    """Whether a table's positions ``x`` are evenly spaced and too many for a select chain."""
    x = np.asarray(x, dtype=float)
    if x.size <= _SELECT_CHAIN_MAX:
        return False
    d = np.diff(x)
    return bool(np.all(np.abs(d - d.mean()) <= _UNIFORM_RTOL * d.mean()))


def _make(kind, p, *, scan_speed=0.0, x_start=0.0, table=None):
    p = np.zeros(5) if p is None else np.pad(np.asarray(p, dtype=float), (0, 5 - len(p)))
    if not np.all(np.isfinite(p)):
        raise ParameterError(f"{kind} surface parameters", p.tolist(), "must be finite")
    if not np.isfinite(scan_speed) or scan_speed < 0:
        raise ParameterError("scan_speed", scan_speed, "a finite speed >= 0 in m/s")
    tx, th = table if table is not None else (np.array([0.0, 1.0]), np.zeros(2))
    return Surface(
        p=p,
        table_x=np.asarray(tx, dtype=float),
        table_h=np.asarray(th, dtype=float),
        scan_speed=float(scan_speed),
        x_start=float(x_start),
        material_x=np.array([0.0, 1.0]),
        material_E=np.ones(2),
        kind=kind,
        has_material=False,
        uniform=_is_uniform(tx) if table is not None else False,
    )


def flat(h: float = 0.0, **kw) -> Surface:
    """Flat sample at height ``h`` [m]."""
    return _make("flat", [h], **kw)


def ramp(h0: float, h1: float, x0: float, x1: float, **kw) -> Surface:
    """Height ``h0`` before ``x0``, rising linearly to ``h1`` at ``x1``, then constant [m]."""
    if not x1 > x0:
        raise ParameterError("ramp x1", x1, f"must exceed x0 = {x0}")
    return _make("ramp", [h0, h1, x0, x1], **kw)


def step(h0: float, h1: float, x_step: float, width: float = 0.0, **kw) -> Surface:
    """A step from ``h0`` to ``h1`` centred at ``x_step``, linear over ``width`` (0: sharp) [m]."""
    if width < 0:
        raise ParameterError("step width", width, "must be >= 0")
    return _make("step", [h0, h1, x_step, width], **kw)


def square(low: float, high: float, period: float, edge: float = 0.0, x_phase: float = 0.0, **kw):
    """Square wave between ``low`` and ``high`` [m], ``period`` [m], edges linear over ``edge``.

    It rises at ``x_phase + n period`` and falls half a period later.
    """
    if not period > 0:
        raise ParameterError("square period", period, "must be > 0")
    if not 0 <= edge < period / 2:
        raise ParameterError("square edge", edge, f"must lie in [0, period/2 = {period / 2})")
    return _make("square", [low, high, period, edge, x_phase], **kw)


def sinusoid(mean: float, amplitude: float, period: float, phase: float = 0.0, **kw) -> Surface:
    """``mean + amplitude sin(2 pi x / period + phase)`` [m]."""
    if not period > 0:
        raise ParameterError("sinusoid period", period, "must be > 0")
    return _make("sinusoid", [mean, amplitude, period, phase], **kw)


def profile(x, h, **kw) -> Surface:
    """Sampled profile h(x) [m], linearly interpolated, constant beyond the ends."""
    x = np.asarray(x, dtype=float)
    h = np.asarray(h, dtype=float)
    if x.ndim != 1 or x.shape != h.shape or x.size < 2:
        raise ParameterError("profile", f"{x.shape} vs {h.shape}", "two equal 1-D arrays, >= 2 points")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(h))):
        raise ParameterError("profile", "non-finite values", "finite x and h")
    if np.any(np.diff(x) <= 0):
        raise ParameterError("profile x", "not increasing", "strictly increasing positions")
    return _make("profile", None, table=(x, h), **kw)


def with_material(surface: Surface, x, E) -> Surface:
    """Attach a sampled sample modulus E_s(x) [Pa] (linear interpolation) to ``surface``."""
    x = np.asarray(x, dtype=float)
    E = np.asarray(E, dtype=float)
    if x.ndim != 1 or x.shape != E.shape or x.size < 2 or np.any(np.diff(x) <= 0):
        raise ParameterError("material", f"{x.shape} vs {E.shape}", "increasing x and E of equal length >= 2")
    if not np.all(np.isfinite(E)) or np.any(E <= 0):
        raise ParameterError("material_E", E.tolist(), "finite moduli > 0 Pa")
    return dataclasses.replace(surface, material_x=x, material_E=E, has_material=True, material_uniform=_is_uniform(x))


def stack(surfaces) -> Surface:
    """One pytree of ``surfaces`` (leading axis: surface) for a vmap over them: profiles of one
    table length, every leaf stacked; evenly spaced tables keep their one-multiply lookup only
    if all of them are evenly spaced (a static flag is one for the stack)."""
    surfaces = list(surfaces)
    uniform = all(s.uniform for s in surfaces)
    material_uniform = all(s.material_uniform for s in surfaces)
    same = [dataclasses.replace(s, uniform=uniform, material_uniform=material_uniform) for s in surfaces]
    return jax.tree.map(lambda *leaves: np.stack(leaves), *same)


def named_surface(name: str, length: float, *, scan_speed: float) -> Surface:
    """The dissertation's calibration surfaces (section 4.1) and a few more, over ``length`` [m].

    flat: 6 nm. ramp: 1 to 375 nm over the length. square: 5 to 15 nm, 5 periods over the
    length, edges 2 % of a period. step: 5 to 15 nm at mid-length, sharp. sine: 10 +- 5 nm,
    5 periods. zero: flat at 0.
    """
    nm = 1e-9
    kw = dict(scan_speed=scan_speed)
    if name == "flat":
        return flat(6 * nm, **kw)
    if name == "zero":
        return flat(0.0, **kw)
    if name == "ramp":
        return ramp(1 * nm, 375 * nm, 0.0, length, **kw)
    if name == "square":
        return square(5 * nm, 15 * nm, length / 5, length / 5 * 0.02, **kw)
    if name == "step":
        return step(5 * nm, 15 * nm, length / 2, 0.0, **kw)
    if name == "sine":
        return sinusoid(10 * nm, 5 * nm, length / 5, **kw)
    raise ParameterError("surface", name, f"one of {', '.join(NAMED_SURFACES)}")


def to_internal(surface: Surface, dtype) -> Surface:
    """Rescale to internal units (nm, nm/us, GPa) and cast to ``dtype``."""
    L = 1.0 / units.LENGTH
    cast = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
    p = jnp.asarray(surface.p, dtype=dtype) * L
    return dataclasses.replace(
        surface,
        p=p,
        table_x=cast(surface.table_x) * L,
        table_h=cast(surface.table_h) * L,
        scan_speed=cast(surface.scan_speed) / units.VELOCITY,
        x_start=cast(surface.x_start) * L,
        material_x=cast(surface.material_x) * L,
        material_E=cast(surface.material_E) / units.PRESSURE,
    )


def position(surface: Surface, t):
    """Lateral tip position x(t) in the surface's units."""
    return surface.x_start + surface.scan_speed * t


def _ramp01(u):
    return jnp.clip(u, 0.0, 1.0)


def height(surface: Surface, x):
    """Sample height sigma at lateral position ``x`` (same length units as the surface)."""
    p = surface.p
    kind = surface.kind
    x = jnp.asarray(x)  # a Python float (a surface's x_start) is welcome
    if kind == "flat":
        return p[0] + 0.0 * x
    if kind == "ramp":
        return p[0] + (p[1] - p[0]) * _ramp01((x - p[2]) / (p[3] - p[2]))
    if kind == "step":
        w = p[3]
        safe_w = jnp.where(w > 0, w, 1.0)
        frac = jnp.where(w > 0, _ramp01((x - p[2]) / safe_w + 0.5), (x >= p[2]).astype(x.dtype))
        return p[0] + (p[1] - p[0]) * frac
    if kind == "square":
        period, edge = p[2], p[3]
        u = jnp.mod(x - p[4], period)
        safe_e = jnp.where(edge > 0, edge, 1.0)
        soft = _ramp01(u / safe_e) - _ramp01((u - 0.5 * period) / safe_e)
        sharp = (u < 0.5 * period).astype(x.dtype)
        return p[0] + (p[1] - p[0]) * jnp.where(edge > 0, soft, sharp)
    if kind == "sinusoid":
        return p[0] + p[1] * jnp.sin(2 * jnp.pi * x / p[2] + p[3])
    if kind == "profile":
        return interp(x, surface.table_x, surface.table_h, uniform=surface.uniform)[0]
    raise ValueError(f"unknown surface kind {kind!r}")


def height_and_slope(surface: Surface, x):
    """(sigma, d sigma / dx) at ``x``: the slope of a profile in closed form, of the other kinds by
    forward-mode differentiation (closed forms too, so both fuse into the step's kernel)."""
    if surface.kind == "profile":
        return interp(x, surface.table_x, surface.table_h, uniform=surface.uniform)
    return jax.jvp(lambda xx: height(surface, xx), (x,), (jnp.ones_like(x),))


_SELECT_CHAIN_MAX = 32  # table sizes up to which `interp` is a chain of selects


def interp(x, xp, fp, *, uniform: bool = False):
    """Linear interpolation of the table (``xp`` increasing, ``fp``) at ``x``, constant beyond
    the ends, with its slope: (value, slope). A short table (<= 32 points, the calibration
    profiles) is a chain of selects over its segments, which fuses into the step's kernel; an
    evenly spaced one (``uniform``: an image line's pixels) finds its segment by one multiply; any
    other the binary search of `jnp.interp`, a loop of its own but logarithmic in its size."""
    n = xp.shape[-1]
    if uniform and n > _SELECT_CHAIN_MAX:
        # the segment from the mean spacing; interpolating with that segment's own end points keeps
        # the value exact to rounding even where rounding picks the neighbouring segment at a knot
        first, last = xp[..., 0], xp[..., n - 1]
        s = (x - first) * ((n - 1) / (last - first))
        i = jnp.clip(jnp.floor(s), 0, n - 2).astype(jnp.int32)
        xp, fp = jnp.asarray(xp), jnp.asarray(fp)
        at = (lambda t, j: t[j]) if xp.ndim == 1 else (lambda t, j: jnp.take_along_axis(t, j[..., None], -1)[..., 0])
        x0, x1, f0, f1 = at(xp, i), at(xp, i + 1), at(fp, i), at(fp, i + 1)
        slope = (f1 - f0) / (x1 - x0)
        inside = (x >= first) & (x < last)
        value = jnp.where(inside, f0 + slope * (x - x0), jnp.where(x < first, fp[..., 0], fp[..., n - 1]))
        return value, jnp.where(inside, slope, 0.0)
    if n > _SELECT_CHAIN_MAX:
        value, slope = jax.jvp(lambda xx: jnp.interp(xx, xp, fp), (x,), (jnp.ones_like(x),))
        return value, slope
    x0, f0, slope = xp[..., 0], fp[..., 0], jnp.zeros_like(x)
    for j in range(n - 1):
        width = xp[..., j + 1] - xp[..., j]
        inside = x >= xp[..., j]
        x0 = jnp.where(inside, xp[..., j], x0)
        f0 = jnp.where(inside, fp[..., j], f0)
        slope = jnp.where(inside, (fp[..., j + 1] - fp[..., j]) / jnp.where(width > 0, width, 1.0), slope)
    beyond = x >= xp[..., n - 1]
    value = jnp.where(beyond, fp[..., n - 1], f0 + slope * (x - x0))
    return value, jnp.where(beyond, 0.0, slope)


def modulus(surface: Surface, x):
    """Sample Young's modulus at ``x`` from the material map (only if ``has_material``)."""
    return interp(x, surface.material_x, surface.material_E, uniform=surface.material_uniform)[0]


def read_profile(path: str, *, flag: str = "--surface profile") -> Surface:
    """The surface of a two-column CSV x_m,h_m [m] (a header line and ``#`` comments allowed),
    scanned at speed 0 (set ``scan_speed`` with `dataclasses.replace`). Bad files raise
    `ParameterError` naming ``flag``."""
    try:
        with open(path) as fh:
            lines = [line for line in fh if line.strip() and not line.lstrip().startswith("#")]
    except OSError as exc:
        raise ParameterError(flag, path, f"a readable CSV of x_m,h_m ({exc.strerror})") from None
    if lines:
        try:
            [float(v) for v in lines[0].split(",")]
        except ValueError:
            lines = lines[1:]  # a header such as x_m,h_m
    try:
        data = np.loadtxt(lines, delimiter=",", ndmin=2)
    except ValueError as exc:
        raise ParameterError(flag, path, f"numbers in two columns x_m,h_m ({exc})") from None
    if data.shape[0] < 2 or data.shape[1] != 2:
        raise ParameterError(flag, path, "two columns x_m,h_m and at least two rows")
    x, h = data[:, 0], data[:, 1]
    if np.max(np.abs(h)) > 1e-5 or np.ptp(x) > 1e-2:
        raise ParameterError(
            flag,
            path,
            f"positions and heights in metres (largest |h| {np.max(np.abs(h)):.3g}, "
            f"x spans {np.ptp(x):.3g}: nm values need a factor 1e-9)",
        )
    return profile(x, h)
