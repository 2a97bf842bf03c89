"""Thermal tune: the free cantilever's thermal noise spectrum and its fit, as instruments calibrate.

`thermal_spectrum` runs the undriven cantilever far from the sample at a temperature (thermal
force on every mode, optional detector noise), each trajectory started in thermal equilibrium,
and returns the deflection's one-sided power spectral density averaged over trajectories and
Welch segments. `fit_modes` fits each resonance with a damped harmonic oscillator's spectrum plus
a white floor, P(f) = P0 f0^4 / ((f0^2 - f^2)^2 + (f f0 / Q)^2) + B, and reads each mode's
variance from the fitted peak's area, pi P0 f0 Q / 2, and its stiffness from equipartition,
k = k_B T / <z^2>.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from .errors import ParameterError
from .model import BOLTZMANN
from .params import Params, replace, validate_params

__all__ = [
    "Spectrum",
    "Equipartition",
    "ModeFit",
    "thermal_spectrum",
    "spectrum_run",
    "equipartition",
    "fit_modes",
    "free_cantilever",
    "thermal_settings",
    "STEPS_PER_PERIOD",
]

STEPS_PER_PERIOD = 128  # of the fastest mode: a frequency error of the scheme ~(w dt)^2 / 24 = 1e-4
DECIMATE = 32  # steps per deflection sample: 4 samples per period of the fastest mode
FAR = 1e-6  # m: the base's height over the sample, where the interaction is ~1e-11 of k


class Spectrum(NamedTuple):
    """``frequency`` [Hz] and ``psd`` [m^2/Hz], the one-sided deflection spectrum; ``segments``
    averaged; ``sample_rate`` [Hz]; ``temperature`` [K]."""

    frequency: np.ndarray
    psd: np.ndarray
    segments: int
    sample_rate: float
    temperature: float


class Equipartition(NamedTuple):
    """Each mode's ``variance`` <z_i^2> [m^2] (time and trajectory mean), its standard error
    ``variance_se`` over trajectories, and ``expected`` k_B T / k_i [m^2]."""

    variance: np.ndarray
    variance_se: np.ndarray
    expected: np.ndarray


class ModeFit(NamedTuple):
    """One fitted resonance: ``frequency_hz``, ``quality_factor``, ``variance_nm2`` (the peak's
    area), ``stiffness_n_m`` (k_B T over that variance), ``floor`` [m^2/Hz] the white background,
    ``peak`` P0 [m^2/Hz] and ``band`` (f_lo, f_hi) [Hz] that was fitted."""

    frequency_hz: float
    quality_factor: float
    variance_nm2: float
    stiffness_n_m: float
    floor: float
    peak: float
    band: tuple

    def curve(self, f):
        """The fitted model at frequencies ``f`` [Hz] (peak plus floor) [m^2/Hz]."""
        return _sho(np.asarray(f, float), self.frequency_hz, self.quality_factor, self.peak) + self.floor

    def as_dict(self) -> dict:
        return {
            "frequency_hz": self.frequency_hz,
            "quality_factor": self.quality_factor,
            "stiffness_n_m": self.stiffness_n_m,
            "variance_nm2": self.variance_nm2,
        }


def _sho(f, f0, Q, P0):
    return P0 * f0**4 / ((f0 * f0 - f * f) ** 2 + (f * f0 / Q) ** 2)


def thermal_settings(params: Params, *, segment_linewidths: float = 0.125):
    """(dt [s], samples per Welch segment) for ``params``: dt resolves the fastest mode with
    `STEPS_PER_PERIOD` steps; a segment is long enough that its frequency resolution is
    ``segment_linewidths`` of the narrowest resonance's linewidth f_i / Q_i (a power of two)."""
    f = np.asarray(params.f, float)
    dt = 1.0 / (STEPS_PER_PERIOD * f.max())
    rate = 1.0 / (DECIMATE * dt)
    linewidth = float(np.min(f / np.asarray(params.Q, float)))
    samples = rate / (segment_linewidths * linewidth)
    return dt, int(2 ** math.ceil(math.log2(samples)))


def _check(temperature, **counts):
    for name, value in counts.items():
        if not (isinstance(value, int) and value >= 1):
            raise ParameterError(name, value, "a whole number >= 1")
    if not (math.isfinite(temperature) and temperature > 0):
        raise ParameterError("temperature", temperature, "a temperature > 0 K")


def free_cantilever(params: Params, temperature: float) -> Params:
    """``params`` undriven (drive amplitudes 0, Q-control off) at ``temperature`` [K], the base
    `FAR` above a sample at 0: the cantilever as a thermal tune sees it."""
    K = params.n_tones
    return validate_params(
        replace(params, drive_amplitude=np.zeros(K), temperature=temperature, detector_noise=0.0, q_gain=0.0, base=FAR)
    )


def spectrum_run(
    params: Params, *, temperature: float = 300.0, segments: int = 4, x64: bool = False, resolution: float = 0.125
):
    """(free cantilever, `Run`, samples per segment) of one thermal-tune trajectory: ``segments``
    Welch segments of deflection samples, one trace record per sample."""
    from .run import make_run

    _check(temperature, segments=segments)
    free = free_cantilever(params, temperature)
    dt, nperseg = thermal_settings(free, segment_linewidths=resolution)
    n_samples = segments * nperseg
    periods = n_samples * DECIMATE * dt * float(np.min(free.drive_frequency))
    # a one-period window: the spectrum needs the trace alone, not the window's reductions
    run = make_run(
        free,
        dt=dt,
        periods=periods,
        window=min(1.0, periods),
        impact="none",
        start="thermal",
        x64=x64,
        records=n_samples,
        chunk=256,
    )
    if run.record_every != DECIMATE or run.n_steps != n_samples * DECIMATE:
        raise ParameterError("segments", segments, "a run whose records are one deflection sample each")
    return free, run, nperseg


def thermal_spectrum(
    params: Params,
    *,
    temperature: float = 300.0,
    detector_noise: float = 0.0,
    segments: int = 2,
    trajectories: int = 64,
    batch: int = 64,
    seed: int = 0,
    x64: bool = False,
    resolution: float = 0.125,
    bar: object | None = None,
) -> Spectrum:
    """The thermal noise spectrum of the free, undriven cantilever ``params``.

    Args:
        params: the cantilever (SI); the drive is switched off and the sample moved away.
        temperature: [K].
        detector_noise: white noise [m/sqrt(Hz)] added to the sampled deflection, as the
            detector's anti-aliased output.
        segments: Welch segments per trajectory (see `thermal_settings`).
        trajectories: independent trajectories averaged.
        batch: trajectories run at once under vmap (memory).
        seed: of the trajectories' random keys.
        x64: float64.
        resolution: a frequency bin, in linewidths of the narrowest mode.
        bar: a tqdm bar over trajectories.

    Returns:
        The averaged `Spectrum`.
    """
    from scipy.signal import welch

    from .simulation import simulate
    from .surfaces import flat

    _check(temperature, segments=segments, trajectories=trajectories, batch=batch)
    if not (math.isfinite(detector_noise) and detector_noise >= 0):
        raise ParameterError("detector_noise", detector_noise, "a density >= 0 m/sqrt(Hz)")
    free, run, nperseg = spectrum_run(
        params, temperature=temperature, segments=segments, x64=x64, resolution=resolution
    )
    rate = 1.0 / (DECIMATE * run.dt)
    sim = jax.jit(jax.vmap(lambda k: simulate(free, flat(0.0), run, key=k).trace.deflection))
    keys = jax.random.split(jax.random.key(seed), trajectories)
    rng = np.random.default_rng(seed)
    psd_sum, count = None, 0
    for start in range(0, trajectories, batch):
        z = np.asarray(sim(keys[start : start + batch]), float) * 1e-9
        if detector_noise > 0:  # the detector's anti-aliased noise at the sample rate
            z = z + rng.normal(0.0, detector_noise * math.sqrt(rate / 2.0), z.shape)
        f, p = welch(z, fs=rate, nperseg=nperseg, axis=-1)
        psd_sum = p.sum(axis=0) if psd_sum is None else psd_sum + p.sum(axis=0)
        count += z.shape[0]
        if bar is not None:
            bar.update(z.shape[0])
    return Spectrum(f, psd_sum / count, count * segments, rate, float(temperature))


def equipartition(
    params: Params,
    *,
    temperature: float = 300.0,
    periods: float = 2000.0,
    trajectories: int = 64,
    seed: int = 0,
    x64: bool = False,
    dt: float | None = None,
) -> Equipartition:
    """Each mode's mean z_i^2 of the free cantilever ``params`` at ``temperature`` [K] over
    ``trajectories`` runs of ``periods`` (of the lowest drive tone), started in equilibrium, as
    one vmapped batch; ``dt`` [s] defaults to `thermal_settings`'."""
    from .run import make_run
    from .simulation import simulate
    from .surfaces import flat

    _check(temperature, trajectories=trajectories)
    free = free_cantilever(params, temperature)
    dt = thermal_settings(free)[0] if dt is None else dt
    run = make_run(free, dt=dt, periods=periods, window=periods, impact="none", start="thermal", x64=x64, records=1)

    def one(key):
        w = simulate(free, flat(0.0), run, key=key).window(free.n_modes, free.n_tones)
        return w.mode_sq / w.count

    keys = jax.random.split(jax.random.key(seed), trajectories)
    var = np.asarray(jax.jit(jax.vmap(one))(keys), float) * 1e-18
    se = var.std(axis=0, ddof=1) / math.sqrt(trajectories) if trajectories > 1 else np.full(var.shape[1], np.nan)
    expected = BOLTZMANN * temperature / np.asarray(free.k, float)
    return Equipartition(var.mean(axis=0), se, expected)


def fit_modes(spectrum: Spectrum, params: Params, *, band_linewidths: float = 30.0) -> list:
    """Fit every resonance of ``spectrum`` (the nominal ``params.f`` place the bands, each
    ``band_linewidths`` linewidths f_i/Q_i to either side, at most halfway to its neighbours);
    least squares on the relative residual (the Welch estimate's scatter is proportional to the
    spectrum). Returns one `ModeFit` per mode."""
    from scipy.optimize import least_squares, minimize

    f_nom = np.asarray(params.f, float)
    q_nom = np.asarray(params.Q, float)
    f, p = spectrum.frequency, spectrum.psd
    kT = BOLTZMANN * spectrum.temperature
    fits = []
    for i, (fi, qi) in enumerate(zip(f_nom, q_nom, strict=True)):
        half = band_linewidths * fi / qi
        lo, hi = fi - half, fi + half
        if i > 0:
            lo = max(lo, 0.5 * (f_nom[i - 1] + fi))
        if i + 1 < len(f_nom):
            hi = min(hi, 0.5 * (fi + f_nom[i + 1]))
        sel = (f > max(lo, 0.0)) & (f < min(hi, 0.5 * spectrum.sample_rate))
        if np.count_nonzero(sel) < 8:
            raise ParameterError("segments", spectrum.segments, f"a spectrum that resolves mode {i} (too few bins)")
        fb, pb = f[sel], p[sel]
        j = int(np.argmax(pb))
        f0, floor = fb[j], max(float(np.min(pb)), 1e-300)
        above = fb[pb > 0.5 * pb[j]]
        width = max(float(above.max() - above.min()), fb[1] - fb[0])
        x0 = np.log([f0, f0 / width, pb[j] / (f0 / width) ** 2, floor])

        def resid(x, fb=fb, pb=pb):
            f0, Q, P0, B = np.exp(x)
            return pb / (_sho(fb, f0, Q, P0) + B) - 1.0

        # a start from least squares on the relative residual, then the Whittle likelihood (the
        # Welch average is a scaled chi-square around the spectrum): its maximum is unbiased,
        # where squared residuals would bias the peak's area by ~1 / segments
        start = least_squares(resid, x0, method="lm").x

        def nll(x, fb=fb, pb=pb):
            f0, Q, P0, B = np.exp(x)
            m = _sho(fb, f0, Q, P0) + B
            return float(np.sum(np.log(m) + pb / m))

        scale = np.abs(start) + 1.0
        best = minimize(
            lambda u, scale=scale: nll(u * scale),
            start / scale,
            method="Nelder-Mead",
            options=dict(xatol=1e-9, fatol=1e-9 * len(fb), maxiter=20000, maxfev=20000),
        )
        f0, Q, P0, B = (float(v) for v in np.exp(best.x * scale))
        variance = math.pi * P0 * f0 * Q / 2.0
        fits.append(ModeFit(f0, Q, variance * 1e18, kT / variance, B, P0, (float(fb[0]), float(fb[-1]))))
    return fits
