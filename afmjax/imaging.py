"""Raster imaging of 2-D samples: every line a closed-loop scan, in order or all at once.

A `Sample` is a square of side ``size`` [m] with a height map h(x, y) [m] and optionally a
Young's modulus map E(x, y) [Pa]. `scan_image` engages the loop once over a flat at height 0
(``warm_periods``) and moves that engaged state onto the first line's starting height. With
``order='sequential'`` (the default) it then scans the lines as a microscope does
(`afmjax.raster`): each line's trace in +x, then its retrace in -x, the state carried from one
scan to the next, a line-to-line feedforward learned where the loop has one; each scan starts
with a ``lead`` at its first height (the fast axis's turnaround). With ``order='independent'``
every line starts from the engaged state moved onto its own first height, all lines at once
under vmap (trace only, no feedforward: faster, but no line knows the last). Each trace record
is binned into its pixel; the images (from the traces) are then

- topography b - A_r [nm] (the base the loop holds, less the set-point: what an AFM reports),
- amplitude error A_r - A [nm] of the loop's estimate,
- per drive tone, the deflection's first harmonic (amplitude [nm], phase [deg]): with two tones,
  mode 2's phase is bimodal AFM's material channel.

The topography error is reported with the image's mean offset removed (an AFM image's height
origin is arbitrary): ``topography_rmse_nm`` = RMS of (topography - offset - true height), the
true height being the sample's height under the tip averaged over the same records.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import surfaces as surf
from .devices import lane_vmap, spread_vmap
from .engage import engaging_run, moved_to
from .errors import ParameterError
from .feedforward import record_times
from .loop import Control, LoopSpec, free_amplitude_nm
from .loop import setpoint_nm as loop_setpoint_nm
from .params import Params
from .progress import tracking
from .raster import raster
from .run import make_run
from .simulation import check_counters, simulate

__all__ = [
    "Sample",
    "SAMPLES",
    "sample",
    "sample_names",
    "line_surfaces",
    "Image",
    "image_runs",
    "scan_image",
    "scan_images",
    "line_positions",
    "ORDERS",
]

ORDERS = ("sequential", "independent")

NM = 1e-9


@dataclasses.dataclass(frozen=True)
class Sample:
    """A square 2-D sample: ``height(x, y)`` [m] and optional ``modulus(x, y, E_base)`` [Pa]
    (``E_base`` the parameter set's sample modulus), both vectorised over numpy arrays [m]."""

    name: str
    size: float
    height: Callable
    modulus: Callable | None = None
    description: str = ""


def _ramp(u):
    return np.clip(u, 0.0, 1.0)


def _steps(size):
    def h(x, y):  # four terraces 2 nm apart, edges at a slant (x + y/4), 2 % of the size wide
        u = (x + 0.25 * y) / size * 4.0
        return 2 * NM * np.clip(np.floor(u) + _ramp((u - np.floor(u) - 0.98) / 0.02), 0, 3)

    return Sample("steps", size, h, description="4 terraces, 2 nm steps at a slant")


def _pits(size):
    centres = [(size * a, size * b) for a in (0.3, 0.7) for b in (0.3, 0.7)]
    radius, wall = size / 8, size / 80

    def h(x, y):  # 2 x 2 round pits 4 nm deep with walls sloping over 1/10 of the radius
        r = np.min([np.hypot(x - cx, y - cy) for cx, cy in centres], axis=0)
        return -4 * NM * (1.0 - _ramp((r - radius) / wall))

    return Sample("pits", size, h, description="2 x 2 round pits, 4 nm deep")


def _grating(size):
    period = size / 4

    def h(x, y):  # lines along y, 5 nm high, half a period wide, edges 2 % of a period
        u = np.mod(x, period) / period
        return 5 * NM * (_ramp(u / 0.02) - _ramp((u - 0.5) / 0.02)) + 0.0 * y

    return Sample("grating", size, h, description="4 lines per size, 5 nm high, duty 0.5")


ROTATION_DEG = 3.0  # the rotated grating's angle to the slow axis


def _rotated(size):
    period, angle = size / 4, np.radians(ROTATION_DEG)

    def h(x, y):  # the grating turned by ROTATION_DEG: its edges move along x from line to line
        u = np.mod(x * np.cos(angle) + y * np.sin(angle), period) / period
        return 5 * NM * (_ramp(u / 0.02) - _ramp((u - 0.5) / 0.02))

    return Sample("rotated", size, h, description=f"the grating rotated {ROTATION_DEG:g} deg (edges move line to line)")


def _caps(x, y, size, caps, cap_r):
    """Spherical caps (x, y as fractions of the side, height [m]) of base radius ``cap_r`` [m] on a
    flat at 0."""
    out = np.zeros(np.broadcast(x, y).shape)
    for a, b, cap_h in caps:
        radius = (cap_r**2 + cap_h**2) / (2 * cap_h)  # sphere through the cap's rim and top
        rho2 = (x - a * size) ** 2 + (y - b * size) ** 2
        out = np.maximum(out, np.sqrt(np.maximum(radius**2 - rho2, 0.0)) - (radius - cap_h))
    return out


def _spheres(size):
    caps = [(0.25, 0.3, 8 * NM), (0.7, 0.35, 8 * NM), (0.45, 0.75, 8 * NM)]

    def h(x, y):  # three spherical caps 8 nm high, base radius size/8, on a flat at 0
        return _caps(x, y, size, caps, size / 8)

    return Sample("spheres", size, h, description="3 spherical caps, 8 nm high, on a flat")


def _mixed(size):
    caps = [(0.2, 0.84, 20 * NM), (0.5, 0.83, 30 * NM), (0.8, 0.85, 25 * NM)]

    def h(x, y):  # along the slow axis: a flat third, then 2 nm terraces, then 20-30 nm particles
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        u = x / size * 4.0
        terraces = 2 * NM * np.clip(np.floor(u) + _ramp((u - np.floor(u) - 0.98) / 0.02), 0, 3)
        return np.where(y < size / 3, 0.0, np.where(y < 2 * size / 3, terraces, _caps(x, y, size, caps, size / 12)))

    return Sample("mixed", size, h, description="flat, then 2 nm terraces, then 20-30 nm particles along y")


def _material(size):
    centres = [(0.3, 0.3), (0.7, 0.7), (0.3, 0.7), (0.7, 0.3)]
    radius = size / 6

    def h(x, y):
        return 0.0 * x + 0.0 * y

    def modulus(x, y, e_base):  # soft (3 GPa, a polymer) round patches in a stiff flat
        r = np.min([np.hypot(x - a * size, y - b * size) for a, b in centres], axis=0)
        soft = 1.0 - _ramp((r - radius) / (0.05 * radius))
        return e_base + (3e9 - e_base) * soft

    return Sample("material", size, h, modulus, "flat, 4 soft (3 GPa) round patches in the preset's modulus")


SAMPLES = {
    "steps": _steps,
    "pits": _pits,
    "grating": _grating,
    "rotated": _rotated,
    "spheres": _spheres,
    "material": _material,
    "mixed": _mixed,
}


def sample_names() -> tuple[str, ...]:
    return tuple(SAMPLES)


def sample(name: str, size: float = 1e-6) -> Sample:
    """The shipped sample ``name`` (`SAMPLES`) over a square of side ``size`` [m]."""
    if name not in SAMPLES:
        raise ParameterError("sample", name, f"one of {', '.join(SAMPLES)}")
    if not (np.isfinite(size) and size > 0):
        raise ParameterError("size", size, "a finite side > 0 m")
    return SAMPLES[name](float(size))


def line_surfaces(smp: Sample, ys, *, scan_speed: float, lead: float, e_base: float, points: int = 1024):
    """One `Surface` per line at heights ``ys`` [m], stacked into one pytree (leading axis: line):
    the line's profile sampled at ``points`` positions, constant ``lead`` [m] before x = 0."""
    x = np.linspace(0.0, smp.size, points)
    lines = []
    for y in np.asarray(ys, dtype=float):
        s = surf.profile(x, smp.height(x, np.full_like(x, y)), scan_speed=scan_speed, x_start=-lead)
        if smp.modulus is not None:
            s = surf.with_material(s, x, smp.modulus(x, np.full_like(x, y), e_base))
        lines.append(s)
    return surf.stack(lines)


class Image(NamedTuple):
    """Images (lines, pixels), nm unless named: ``topography`` b - A_r, ``truth`` the sample's
    height, ``error`` A_r - A, ``tone_amplitude`` and ``tone_phase_deg`` (lines, pixels, K);
    ``x_nm``, ``y_nm`` pixel centres; ``topography_rmse_nm`` and ``offset_nm`` (see the module);
    ``probe_loss_fraction`` of records with the estimate above (A_r + A_f)/2; ``schedule`` per
    scan (trace 0, retrace 0, trace 1, ...) the (theta, Kp, Ki [1/s], feedforward gain) a
    self-retuning loop ran with (`afmjax.adaptation`; None for a fixed loop). What the sample
    feels over every scan (trace and retrace, turnarounds included): ``sample_aj_per_period``
    the energy it takes per drive period [aJ] and ``impulse_fn_s`` the mean impulse of an
    impact [fN s] (0 without impacts)."""

    topography: np.ndarray
    truth: np.ndarray
    error: np.ndarray
    tone_amplitude: np.ndarray
    tone_phase_deg: np.ndarray
    x_nm: np.ndarray
    y_nm: np.ndarray
    topography_rmse_nm: float
    offset_nm: float
    probe_loss_fraction: float
    schedule: np.ndarray | None = None
    sample_aj_per_period: float = float("nan")
    impulse_fn_s: float = float("nan")


_MAX_RECORD = 4096
_raster_jit = jax.jit(lambda p, s, run, y0, c, k: raster(p, s, run, y0, c, key=k), static_argnums=2)


def _tracking(bar):
    import contextlib

    return contextlib.nullcontext() if bar is None else tracking(bar)


def line_positions(smp: Sample, lines: int) -> np.ndarray:
    """The y [m] of the ``lines`` lines an image scans: (k + 1/2) size / lines."""
    return (np.arange(lines) + 0.5) * smp.size / lines


def _scanned_lines(smp: Sample, lines: int, params: Params, scan_speed: float, lead: float):
    """(y of each line [m], the lines as stacked surfaces, each line's first height [m])."""
    ys = line_positions(smp, lines)
    stacked = line_surfaces(smp, ys, scan_speed=scan_speed, lead=lead, e_base=float(params.E_sample))
    first = np.array([smp.height(np.zeros(1), np.full(1, y))[0] for y in ys])
    return ys, stacked, first


def _check_order(order: str, spec: LoopSpec) -> None:
    """``order`` one of `ORDERS`, and sequential for a loop that learns from the last line."""
    if order not in ORDERS:
        raise ParameterError("order", order, f"one of {', '.join(ORDERS)}")
    if order == "independent" and (spec.feedforward or spec.adapt):
        wanted = "sequential for a loop that learns from the last line (feedforward or adapt)"
        raise ParameterError("order", order, wanted)


def image_runs(
    params: Params,
    smp: Sample,
    spec: LoopSpec,
    *,
    dt: float,
    scan_speed: float,
    lines: int = 16,
    pixels: int = 32,
    warm_periods: float = 600.0,
    lead_periods: float = 100.0,
    mode: str = "exact",
    impact: str = "reset",
    progress: bool = False,
):
    """The runs `scan_image` makes, checked: (engaging run, line run, lead [m] before each line)."""
    for name, value in (("lines", lines), ("pixels", pixels)):
        if not (isinstance(value, int) and 1 <= value <= 4096):
            raise ParameterError(name, value, "a whole number from 1 to 4096")
    if not (np.isfinite(scan_speed) and scan_speed > 0):
        raise ParameterError("scan_speed", scan_speed, "a finite speed > 0 m/s")
    for name, value in (("warm_periods", warm_periods), ("lead_periods", lead_periods)):
        if not (np.isfinite(value) and value >= 0):
            raise ParameterError(name, value, "a number of periods >= 0")
    f_low = float(np.min(params.drive_frequency))
    warm_run = engaging_run(params, spec, dt=dt, periods=warm_periods, mode=mode, impact=impact, progress=progress)
    lead = scan_speed * lead_periods / f_low
    line_time = (lead + smp.size) / scan_speed
    steps_per_pixel = smp.size / pixels / scan_speed / dt
    # at least four records per pixel (a pixel averages them); a record (= a chunk of the scan)
    # of at most 4096 steps, so that a slow scan does not hold huge chunks of states in memory
    record = max(1, min(int(steps_per_pixel // 4), _MAX_RECORD))
    n_steps = int(round(line_time / dt))
    chunk = record * max(1, 1024 // record)  # whole records; short chunks cost ~5x per step
    run = make_run(
        params,
        dt=dt,
        periods=line_time * f_low,
        window=line_time * f_low,  # the whole scan: what the sample takes (the steps are the same)
        mode=mode,
        impact=impact,
        loop=spec,
        records=max(1, n_steps // record),
        chunk=chunk,
        observe="image",  # the loop's records and their harmonics, summed in the step loop
        progress=progress,
    )
    return warm_run, run, lead


def scan_image(
    params: Params,
    smp: Sample,
    control: Control,
    spec: LoopSpec,
    *,
    dt: float,
    scan_speed: float,
    lines: int = 16,
    pixels: int = 32,
    warm_periods: float = 600.0,
    lead_periods: float = 100.0,
    mode: str = "exact",
    impact: str = "reset",
    progress: tuple | None = None,
    order: str = "sequential",
    key: jax.Array | None = None,
) -> Image:
    """Raster-scan ``smp`` with the feedback loop: the lines in order (trace, retrace), or each from the engaged state.

    Args:
        params: the instrument (SI); ``params.base`` is where engaging starts, above a flat at 0.
        smp: the 2-D sample (`sample`).
        control: the loop's numeric settings (`afmjax.make_control`).
        spec: the loop's static choices.
        dt: time step [s].
        scan_speed: tip speed along a line [m/s].
        lines: scan lines, run at once under vmap.
        pixels: pixels per line.
        warm_periods: the engaging run over a flat, in drive periods.
        lead_periods: settling at each line's first height before it is scanned, in periods.
        mode: 'exact' or 'smooth'.
        impact: 'reset' or 'none'.
        progress: None, or a pair of bars over steps (engaging, lines), `afmjax.progress.bar`.
        order: 'sequential' (trace then retrace, line after line, the state carried on) or
            'independent' (every line from the engaged state, at once under vmap).
        key: the random key of a run with noise (``params.temperature`` or ``detector_noise``):
            split into the engaging run's and the lines' streams; a fixed key, the same image.

    Returns:
        An `Image` (topography, truth, amplitude error and the tones' harmonics, in nm and deg).
    """
    _check_order(order, spec)
    warm_bar, line_bar = (None, None) if progress is None else progress
    warm_run, run, lead = image_runs(
        params,
        smp,
        spec,
        dt=dt,
        scan_speed=scan_speed,
        lines=lines,
        pixels=pixels,
        warm_periods=warm_periods,
        lead_periods=lead_periods,
        mode=mode,
        impact=impact,
        progress=progress is not None,
    )
    if (run.noise or warm_run.noise) and key is None:
        raise ParameterError("key", None, "a random key (jax.random.key(seed)) for an image with noise")
    warm_key = None
    if key is not None:  # the engaging run draws its own streams, the lines theirs
        warm_key, key = jax.random.split(key)
    with _tracking(warm_bar):
        warm = simulate(params, surf.flat(0.0), warm_run, control=control, throw=True, key=warm_key)
    ys, stacked, first = _scanned_lines(smp, lines, params, scan_speed, lead)
    with _tracking(line_bar):
        if order == "sequential":
            start = moved_to(warm.state, params, warm_run, float(first[0]))
            scanned = jax.block_until_ready(_raster_jit(params, stacked, run, start, control, key))
            counters, trace = scanned.counters, jax.tree.map(lambda a: a[0::2], scanned.trace)
            acc = scanned.acc
            schedule = None if scanned.schedule is None else np.asarray(scanned.schedule, dtype=float)
        else:
            schedule = None
            initial = moved_to(warm.state, params, warm_run, first)
            keys = None if key is None else jax.random.split(key, lines)
            result = lane_vmap(lambda s, y0, k: simulate(params, s, run, initial=y0, control=control, key=k))(
                stacked, initial, keys
            )
            result = jax.block_until_ready(result)
            counters, trace, acc = result.counters, result.trace, result.acc
    return _image_of(params, smp, control, run, lead, ys, pixels, scan_speed, counters, trace, acc, schedule)


@functools.lru_cache(maxsize=8)
def _over_keys(warm_run, run):
    """(engaging runs, lines in order) of one key each, the keys spread over the devices."""

    def warm(p, c, k):
        return spread_vmap(lambda kk: simulate(p, surf.flat(0.0), warm_run, control=c, key=kk), lane_pad=True)(k)

    def lines(p, s, y0, c, k):
        return spread_vmap(lambda y, kk: raster(p, s, run, y, c, key=kk), lane_pad=True)(y0, k)

    return jax.jit(warm), jax.jit(lines)


def scan_images(
    params: Params,
    smp: Sample,
    control: Control,
    spec: LoopSpec,
    *,
    keys,
    dt: float,
    scan_speed: float,
    lines: int = 16,
    pixels: int = 32,
    warm_periods: float = 600.0,
    lead_periods: float = 100.0,
    mode: str = "exact",
    impact: str = "reset",
    order: str = "sequential",
) -> list[Image]:
    """`scan_image` of one sample on each of ``keys`` (a sequence of random keys: the noise's
    replicas), every key's engaging run and lines at once under vmap: several images of one loop
    for little more than the time of one (a single image's step runs one trajectory; a batch of
    them fills the vector lanes, and the keys are spread over the devices,
    `afmjax.devices`). The other arguments are `scan_image`'s; image k is
    ``scan_image(..., key=keys[k])``'s (tested). No progress bars."""
    keys = list(keys)
    if not keys:
        raise ParameterError("keys", keys, "one or more random keys (jax.random.key(seed))")
    _check_order(order, spec)
    opts = dict(dt=dt, scan_speed=scan_speed, lines=lines, pixels=pixels, warm_periods=warm_periods)
    warm_run, run, lead = image_runs(
        params, smp, spec, **opts, lead_periods=lead_periods, mode=mode, impact=impact, progress=False
    )
    split = jax.vmap(jax.random.split)(jnp.stack(keys))  # (keys, 2): as scan_image splits each
    warm_keys, line_keys = split[:, 0], split[:, 1]
    warm_fn, lines_fn = _over_keys(warm_run, run)
    warm = warm_fn(params, control, warm_keys)
    check_counters(warm.counters, warm_run)
    ys, stacked, first = _scanned_lines(smp, lines, params, scan_speed, lead)
    if order == "sequential":
        start = jax.vmap(lambda st: moved_to(st, params, warm_run, float(first[0])))(warm.state)
        scanned = jax.block_until_ready(lines_fn(params, stacked, start, control, line_keys))
        per = [
            (
                scanned.counters[i],
                jax.tree.map(lambda a, i=i: a[i, 0::2], scanned.trace),
                scanned.acc[i],
                None if scanned.schedule is None else np.asarray(scanned.schedule[i], dtype=float),
            )
            for i in range(len(keys))
        ]
    else:

        def one_key(state, key):
            initial = moved_to(state, params, warm_run, first)
            line_key = jax.random.split(key, lines)
            return lane_vmap(lambda s, y0, k: simulate(params, s, run, initial=y0, control=control, key=k))(
                stacked, initial, line_key
            )

        result = jax.block_until_ready(jax.vmap(one_key)(warm.state, line_keys))
        per = [
            (result.counters[i], jax.tree.map(lambda a, i=i: a[i], result.trace), result.acc[i], None)
            for i in range(len(keys))
        ]
    return [_image_of(params, smp, control, run, lead, ys, pixels, scan_speed, *p) for p in per]


def _image_of(params, smp, control, run, lead, ys, pixels, scan_speed, counters, trace, acc, schedule) -> Image:
    """The `Image` of one scan's records: ``trace`` (lines, records, ...), ``acc`` (scans, ...)."""
    check_counters(counters, run)
    trace = jax.tree.map(lambda a: np.asarray(a, dtype=float), trace)  # each (lines, records, ...)
    t = record_times(run)
    x = -lead + scan_speed * t
    inside = (x >= 0) & (x < smp.size)
    pix = np.clip((x[inside] / smp.size * pixels).astype(int), 0, pixels - 1)
    count = np.maximum(np.bincount(pix, minlength=pixels), 1)

    def binned(values):  # (lines, records, ...) -> (lines, pixels, ...) pixel means
        v = values[:, inside]
        out = np.zeros((v.shape[0], pixels) + v.shape[2:])
        np.add.at(out, (slice(None), pix), v)
        return out / count.reshape((1, pixels) + (1,) * (v.ndim - 2))

    setpoint_nm = float(loop_setpoint_nm(params, control))
    free_nm = float(free_amplitude_nm(params, control))
    topo = binned(trace.base) - setpoint_nm
    truth = binned(trace.sample)
    # pixels average the records' (A cos phi, A sin phi) before taking amplitude and phase
    harmonics = binned(trace.harmonics)
    offset = float(np.mean(topo - truth))
    lost = np.mean(trace.estimate[:, inside] > 0.5 * (setpoint_nm + free_nm))
    return Image(
        topography=topo,
        truth=truth,
        error=setpoint_nm - binned(trace.estimate),
        tone_amplitude=np.hypot(harmonics[..., 0], harmonics[..., 1]),
        tone_phase_deg=np.degrees(np.arctan2(harmonics[..., 1], harmonics[..., 0])),
        x_nm=(np.arange(pixels) + 0.5) * smp.size / pixels / NM,
        y_nm=ys / NM,
        topography_rmse_nm=float(np.sqrt(np.mean((topo - offset - truth) ** 2))),
        offset_nm=offset,
        probe_loss_fraction=float(lost),
        schedule=schedule,
        **_sample_load(acc, params, run),
    )


def _sample_load(acc, params: Params, run) -> dict:
    """The image's `Image.sample_aj_per_period` and `Image.impulse_fn_s` from its scans' packed
    window sums ``acc`` (scans, ...): each scan's window is the whole scan."""
    from .contact import impulse_fn_s
    from .reductions import Acc

    w = jax.vmap(Acc.of(acc[0], params.n_modes, params.n_tones).unpack)(jnp.asarray(acc))
    periods = float(np.sum(w.count)) * run.dt * float(np.min(np.asarray(params.drive_frequency)))
    impacts = float(np.sum(w.impacts))
    impulse = float(impulse_fn_s(params, np.sum(w.sum_speed)))
    return dict(
        sample_aj_per_period=float(np.sum(w.sample_loss)) / periods,
        impulse_fn_s=impulse / impacts if impacts > 0 else 0.0,
    )
