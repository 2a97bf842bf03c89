"""``afmjax thermal``: the thermal tune, the free cantilever's noise spectrum fitted per mode.

A thin layer over `afmjax.thermal.thermal_spectrum` and `afmjax.thermal.fit_modes`.
"""

from __future__ import annotations

import json
import math

from ..errors import ParameterError
from ..presets import get_preset
from . import common
from .app import Command


def add_arguments(p):
    """The flags of ``afmjax thermal``."""
    common.add_instrument_flags(p)
    p.add_argument("--temperature", type=float, default=300.0, help="temperature [K] (default 300)")
    p.add_argument(
        "--detector-noise-fm",
        type=float,
        default=0.0,
        help="detector noise density [fm/sqrt(Hz)] added to the measured deflection (default 0)",
    )
    p.add_argument("--trajectories", type=int, default=64, help="independent trajectories averaged (default 64)")
    p.add_argument(
        "--segments",
        type=int,
        default=2,
        help="Welch segments per trajectory, each resolving 1/8 of the narrowest linewidth (default 2)",
    )
    p.add_argument("--batch", type=int, default=64, help="trajectories run at once (memory; default 64)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--x64", action="store_true", help="integrate in float64 (default float32)")
    common.add_output_flags(p, plot="save the spectrum with its fit (PNG)")
    common.long_flags(p)


def run(args) -> int:
    """Run ``afmjax thermal`` on the parsed flags ``args``; returns the exit status."""
    import jax

    from ..estimate import check, estimate
    from ..progress import bar
    from ..thermal import fit_modes, spectrum_run, thermal_spectrum

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    preset = get_preset(args.preset)
    common.check_plot_path(args.plot)
    common.refuse_set_base(args.set)
    params = common.instrument_params(args, preset)
    if not (math.isfinite(args.temperature) and args.temperature > 0):
        raise ParameterError("--temperature", args.temperature, "a temperature > 0 K")
    if not (math.isfinite(args.detector_noise_fm) and args.detector_noise_fm >= 0):
        raise ParameterError("--detector-noise-fm", args.detector_noise_fm, "a density >= 0 fm/sqrt(Hz)")
    for flag, value in (("--trajectories", args.trajectories), ("--segments", args.segments), ("--batch", args.batch)):
        if value < 1:
            raise ParameterError(flag, value, "a whole number >= 1")
    free, run, nperseg = spectrum_run(params, temperature=args.temperature, segments=args.segments, x64=args.x64)
    batch = min(args.batch, args.trajectories)
    est = estimate(run, free.n_modes, free.n_tones, trajectories=batch)
    est = est._replace(seconds=est.seconds * args.trajectories / batch)
    if args.dry_run:
        return common.dry_run(args, est)
    check(est, flags="--batch/--segments", what="batch of trajectories")
    progress = bar(args.trajectories, desc="thermal", unit="trajectory", quiet=args.quiet)
    spectrum = thermal_spectrum(
        params,
        temperature=args.temperature,
        detector_noise=args.detector_noise_fm * 1e-15,
        segments=args.segments,
        trajectories=args.trajectories,
        batch=batch,
        seed=args.seed,
        x64=args.x64,
        bar=progress,
    )
    progress.close()
    fits = fit_modes(spectrum, params)
    out = {
        "preset": preset.name,
        "temperature_k": args.temperature,
        "segments": spectrum.segments,
        "sample_rate_hz": spectrum.sample_rate,
        "resolution_hz": float(spectrum.frequency[1] - spectrum.frequency[0]),
        "modes": [fit.as_dict() for fit in fits],
        "provenance": common.provenance_of(
            args, free, dt_s=run.dt, samples_per_segment=nperseg, trajectories=args.trajectories, seed=args.seed
        ),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"thermal tune of {preset.name} at {args.temperature:g} K: {spectrum.segments} segments, "
            f"resolution {out['resolution_hz']:.3g} Hz"
        )
        for i, fit in enumerate(fits):
            print(
                f"  mode {i}: f {fit.frequency_hz / 1e3:.4f} kHz (nominal {float(params.f[i]) / 1e3:.4f}), "
                f"Q {fit.quality_factor:.4g} ({float(params.Q[i]):.4g}), k {fit.stiffness_n_m:.4g} N/m "
                f"({float(params.k[i]):.4g}), <z^2> {fit.variance_nm2:.4g} nm^2"
            )
    if args.plot:
        from ..plotting import plot_thermal

        plot_thermal(spectrum, fits, args.plot, title=f"thermal tune, {preset.name} at {args.temperature:g} K")
        common.stamp(args.plot, out["provenance"])
        if not args.json:
            print(f"plot written to {args.plot}")
    return 0


COMMAND = Command(
    "thermal", "thermal tune: the free cantilever's noise spectrum, fitted f, Q and k per mode", add_arguments, run
)
