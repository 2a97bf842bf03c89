"""Command line: ``afmjax simulate``, ``afmjax image``, ``afmjax dynamics``, ``afmjax presets``.

Bad input prints one line ``afmjax: error: ...`` naming the parameter and exits with status 2;
a run that diverges prints why and exits with status 3. Flags are in the units their names say.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from . import interrupt
from .errors import ParameterError, SimulationDiverged
from .loop import setpoint_nm
from .presets import PRESETS, get_preset
from .simulation import IMPACTS, MODES, STARTS

__all__ = ["main", "build_parser"]

DEFAULT_SURFACE_LENGTH_UM = 1.0


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        self.exit(2, f"afmjax: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="afmjax", description="Differentiable tapping-mode / bimodal AFM simulator")
    parser.add_argument("--version", action="version", version=f"afmjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sim = sub.add_parser("simulate", help="run one fixed-base simulation and report window observables")
    sim.add_argument("--preset", default="tapping", help=f"parameter set: {', '.join(PRESETS)} (default tapping)")
    sim.add_argument(
        "--base-nm",
        type=float,
        help="base height [nm] above the surface under the tip at the start (default: the preset's; "
        "with a loop, where engaging starts)",
    )
    sim.add_argument("--allow-base-inside", action="store_true", help="allow a base height <= 0 (tip in the sample)")
    sim.add_argument(
        "--surface",
        default=None,
        help="flat (6 nm), zero, ramp (1-375 nm), square (5/15 nm), step, sine, or profile:FILE.csv "
        "(two columns x_m,h_m); default: the preset's",
    )
    sim.add_argument("--surface-length-um", type=float, default=DEFAULT_SURFACE_LENGTH_UM, help="surface extent [um]")
    sim.add_argument("--scan-speed-um-s", type=float, help="scan speed [um/s] (default: the surface spans the run)")
    sim.add_argument("--periods", type=float, help="run length in periods of the lowest drive tone")
    sim.add_argument("--duration-us", type=float, help="run length [us] (instead of --periods)")
    sim.add_argument("--window", type=float, help="periods at the end used for observables (default 20)")
    sim.add_argument("--dt-ns", type=float, help="time step [ns] (default: the preset's)")
    sim.add_argument("--mode", default="exact", help="exact (impact reset) or smooth (penalty contact)")
    sim.add_argument("--impact", default=None, help="reset (impact law) or none (forces only); default: preset's")
    sim.add_argument(
        "--start",
        default=None,
        help="rest (zero state), free (steady free oscillation) or engaged (the loop settled at the "
        "set-point over the first height; the default with a loop, rest without)",
    )
    sim.add_argument("--x64", action="store_true", help="integrate in float64 (default float32)")
    sim.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a field (SI)")
    _add_noise_flags(sim)
    sim.add_argument("--plot", metavar="FILE", help="save the trajectory plot (PNG)")
    _add_loop_flags(sim.add_argument_group("feedback loop (the base follows the controller; --base-nm is its start)"))
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    _long_flags(sim)

    img = sub.add_parser("image", help="raster-scan a 2-D sample with the feedback loop and save the images")
    img.add_argument("--preset", default="tapping", help=f"parameter set: {', '.join(PRESETS)} (default tapping)")
    img.add_argument("--sample", default="grating", help="steps, pits, grating, spheres or material (default grating)")
    # the defaults finish in under a minute on 2 cores; an instrument's 1 um at 10 um/s is ~100x that
    img.add_argument("--size-um", type=float, default=0.25, help="side of the square sample [um] (default 0.25)")
    img.add_argument("--lines", type=int, default=4, help="scan lines, run in parallel (default 4)")
    img.add_argument("--pixels", type=int, default=16, help="pixels per line (default 16)")
    img.add_argument("--scan-speed-um-s", type=float, default=25.0, help="tip speed along a line [um/s] (default 25)")
    img.add_argument("--dt-ns", type=float, default=8.0, help="time step [ns] (default 8, as the tuning runs)")
    img.add_argument("--base-nm", type=float, help="base height [nm] above the surface where engaging starts "
                     "(default: the preset's)")  # fmt: skip
    img.add_argument("--warm-periods", type=float, default=800.0, help="engaging run over a flat [periods]")
    img.add_argument("--lead-periods", type=float, default=100.0, help="settling before each line [periods]")
    img.add_argument("--mode", default="exact", help="exact (impact reset) or smooth (penalty contact)")
    img.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a field (SI)")
    img.add_argument("--plot", metavar="FILE", help="save the images (PNG)")
    img.add_argument("--npz", metavar="FILE", help="save the image arrays (NumPy .npz)")
    img.add_argument("--json", action="store_true", help="print one JSON object, images included")
    _long_flags(img)
    _add_loop_flags(img.add_argument_group("feedback loop (default: lock-in PI, Kp = 3, Ki = 6.6e4 /s)"))
    img.set_defaults(controller="pi", kp=3.0, ki=6.6e4)

    dyn = sub.add_parser("dynamics", help="nonlinear dynamics: approach-retract curves, bifurcations, regime maps")
    dsub = dyn.add_subparsers(dest="what", required=True, parser_class=_Parser)
    app = dsub.add_parser("approach", help="amplitude/phase vs base height, approaching then retracting")
    app.add_argument("--from-nm", type=float, required=True, help="first base height b [nm] above the flat at 0")
    app.add_argument("--to-nm", type=float, required=True, help="turning base height [nm]")
    app.add_argument("--step-nm", type=float, required=True, help="base step [nm] (> 0)")
    bif = dsub.add_parser("bifurcation", help="stroboscopic (Poincare) samples against one parameter")
    bif.add_argument("--parameter", default="base", help="a Params field, or with a loop a Control field (kp, ki...)")
    bif.add_argument("--values", required=True, help="START:STOP:COUNT (evenly spaced) or V1,V2,... in SI units")
    bif.add_argument("--no-continuation", action="store_true", help="start every value from the free oscillation")
    reg = dsub.add_parser("regimes", help="motion regime over a 2-D grid of two parameters")
    reg.add_argument("--x", default="base", help="parameter on the x axis (default base)")
    reg.add_argument("--x-values", required=True, help="START:STOP:COUNT or V1,V2,... (SI)")
    reg.add_argument("--y", default="drive_frequency", help="parameter on the y axis (default drive_frequency)")
    reg.add_argument("--y-values", required=True, help="START:STOP:COUNT or V1,V2,... (SI)")
    for p, (periods, window) in ((app, (300, 50)), (bif, (400, 64)), (reg, (300, 64))):
        p.add_argument("--preset", default="tapping", help=f"parameter set: {', '.join(PRESETS)} (default tapping)")
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a field (SI)")
        p.add_argument("--periods", type=float, default=periods, help=f"drive periods per point (default {periods})")
        p.add_argument("--window", type=float, default=window, help=f"observed periods at the end (default {window})")
        p.add_argument("--dt-ns", type=float, help="time step [ns] (default: the preset's)")
        p.add_argument("--mode", default="exact", help="exact (impact reset) or smooth (penalty contact)")
        p.add_argument("--impact", default=None, help="reset or none (default: the preset's)")
        p.add_argument("--x64", action="store_true", help="integrate in float64")
        p.add_argument("--plot", metavar="FILE", help="save the plot (PNG)")
        p.add_argument("--json", action="store_true", help="print one JSON object")
        _long_flags(p)
        if p is not app:
            _add_loop_flags(p.add_argument_group("feedback loop (for Control-field parameters such as kp, ki)"))

    rep = sub.add_parser("reproduce", help="regenerate the dissertation's Figures 4.1-4.11 into a folder")
    rep.add_argument("--out", required=True, help="output folder (created if missing)")
    rep.add_argument("--figures", help="comma list of figure names (default all: fig4_1 .. fig4_11)")
    rep.add_argument("--json", action="store_true", help="print the figures' numbers as one JSON object")
    _long_flags(rep, dry_run=False)

    th = sub.add_parser(
        "thermal", help="thermal tune: the free cantilever's noise spectrum, fitted f, Q and k per mode"
    )
    th.add_argument("--preset", default="tapping", help=f"parameter set: {', '.join(PRESETS)} (default tapping)")
    th.add_argument("--temperature", type=float, default=300.0, help="temperature [K] (default 300)")
    th.add_argument(
        "--detector-noise-fm",
        type=float,
        default=0.0,
        help="detector noise density [fm/sqrt(Hz)] added to the measured deflection (default 0)",
    )
    th.add_argument("--trajectories", type=int, default=64, help="independent trajectories averaged (default 64)")
    th.add_argument(
        "--segments",
        type=int,
        default=2,
        help="Welch segments per trajectory, each resolving 1/8 of the narrowest linewidth (default 2)",
    )
    th.add_argument("--batch", type=int, default=64, help="trajectories run at once (memory; default 64)")
    th.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    th.add_argument("--x64", action="store_true", help="integrate in float64 (default float32)")
    th.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a field (SI)")
    th.add_argument("--plot", metavar="FILE", help="save the spectrum with its fit (PNG)")
    th.add_argument("--json", action="store_true", help="print one JSON object")
    _long_flags(th)

    pre = sub.add_parser("presets", help="list the presets and their parameters")
    pre.add_argument("--json", action="store_true", help="every field of every preset, SI, as JSON")
    return parser


def _long_flags(p, *, dry_run=True):
    p.add_argument("--quiet", action="store_true", help="no progress bar (stderr)")
    if dry_run:
        p.add_argument("--dry-run", action="store_true", help="print the run's steps, memory and time; run nothing")


def _add_noise_flags(p):
    g = p.add_argument_group("noise (off by default)")
    g.add_argument("--temperature", type=float, help="thermal force on every mode at this temperature [K] (0: off)")
    g.add_argument(
        "--detector-noise-fm",
        type=float,
        help="white noise [fm/sqrt(Hz)] on the deflection the feedback loop reads (0: off)",
    )
    g.add_argument("--seed", type=int, default=0, help="random seed of the noise (default 0)")


def _noise_overrides(args):
    """--temperature / --detector-noise-fm as --set overrides (checked as every field is)."""
    out = []
    if getattr(args, "temperature", None) is not None:  # commands without the noise flags: none
        out.append(("temperature", None, [args.temperature]))
    if getattr(args, "detector_noise_fm", None) is not None:
        out.append(("detector_noise", None, [args.detector_noise_fm * 1e-15]))
    return out


def _noiseless(params, command):
    """Refuse noise where ``command`` does not draw it (its runs have no random keys)."""
    for name in ("temperature", "detector_noise"):
        value = float(getattr(params, name))
        if value > 0:
            raise ParameterError(f"--set {name}", value, f"0: `afmjax {command}` runs without noise (simulate, "
                                 "thermal, and tune/sweep --replica-noise thermal draw it)")  # fmt: skip


def _add_loop_flags(loop):
    loop.add_argument("--controller", default="off", help="off, p, pi, pid, pii, piid (eq. 2.3) or hybrid")
    loop.add_argument("--kp", type=float, default=0.0, help="proportional gain [-]")
    loop.add_argument("--ki", type=float, default=0.0, help="integral gain [1/s]")
    loop.add_argument("--kii", type=float, default=0.0, help="double-integral gain [1/s^2]")
    loop.add_argument("--kd", type=float, default=0.0, help="derivative gain [s]")
    loop.add_argument("--setpoint", type=float, default=0.9, help="A_r / A_f, in (0, 1) (default 0.9)")
    loop.add_argument(
        "--estimator",
        help="ideal (b - sigma, eq. 3.8), peak, lockin or sync (I/Q over each drive period) (default: the preset's)",
    )
    loop.add_argument("--lockin-bandwidth-hz", type=float, default=20e3, help="lock-in low-pass corner [Hz]")
    loop.add_argument("--lockin-order", type=int, default=2, help="lock-in low-pass order (stages)")
    loop.add_argument("--base-range-nm", default="-1000,1000", help="actuator range MIN,MAX [nm]")
    loop.add_argument("--no-anti-windup", action="store_true", help="let the integrators wind up at the limits")
    loop.add_argument(
        "--piezo-frequency-hz",
        type=float,
        default=0.0,
        help="Z piezo resonance [Hz]: second-order actuator (default 0: ideal actuator)",
    )
    loop.add_argument("--piezo-damping", type=float, default=0.7, help="Z piezo damping ratio (default 0.7)")
    loop.add_argument(
        "--control-every",
        type=int,
        default=1,
        help="controller sample period in steps, zero-order hold between (default 1)",
    )
    for name, unit in (("kp2", "-"), ("ki2", "1/s"), ("kii2", "1/s^2"), ("kd2", "s")):
        loop.add_argument(
            f"--{name}", type=float, default=0.0, help=f"hybrid PID: gain while the probe is lost [{unit}]"
        )
    loop.add_argument(
        "--loss-ratio",
        type=float,
        default=0.5,
        help="hybrid PID: probe lost above A_r + ratio (A_f - A_r) (default 0.5)",
    )


def _choice(name, value, allowed):
    if value not in allowed:
        raise ParameterError(name, value, f"one of {', '.join(allowed)}")
    return value


def _positive(name, value):
    if value is None:
        return None
    if not (math.isfinite(value) and value > 0):
        raise ParameterError(name, value, "a finite number > 0")
    return value


def _load_profile(path):
    """A two-column CSV x_m,h_m [m], with or without a header line."""
    from . import surfaces

    flag = "--surface profile"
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
        raise ParameterError(flag, path, f"positions and heights in metres (largest |h| {np.max(np.abs(h)):.3g}, "
                             f"x spans {np.ptp(x):.3g}: nm values need a factor 1e-9)")  # fmt: skip
    return surfaces.profile(x, h)


def _surface(args, name, duration_s):
    import dataclasses

    from . import surfaces

    length = _positive("--surface-length-um", args.surface_length_um) * 1e-6
    speed_um_s = args.scan_speed_um_s
    if speed_um_s is not None and not (math.isfinite(speed_um_s) and speed_um_s >= 0):
        raise ParameterError("--scan-speed-um-s", speed_um_s, "a finite speed >= 0")
    speed = length / duration_s if speed_um_s is None else speed_um_s * 1e-6
    if name.startswith("profile:"):
        return dataclasses.replace(_load_profile(name.split(":", 1)[1]), scan_speed=speed)
    return surfaces.named_surface(name, length, scan_speed=speed)


def _loop(args, preset):
    """(Control, LoopSpec) from the loop flags, or (None, None) with --controller off."""
    from .loop import make_control

    if args.controller == "off":
        for flag in ("kp", "ki", "kii", "kd", "kp2", "ki2", "kii2", "kd2"):
            if getattr(args, flag) != 0.0:
                raise ParameterError(f"--{flag}", getattr(args, flag), "needs --controller p|pi|pid|pii|piid")
        return None, None
    try:
        lo, hi = (float(v) * 1e-9 for v in args.base_range_nm.split(","))
    except ValueError:
        raise ParameterError("--base-range-nm", args.base_range_nm, "MIN,MAX in nm") from None
    return make_control(
        args.controller,
        kp=args.kp,
        ki=args.ki,
        kii=args.kii,
        kd=args.kd,
        setpoint=args.setpoint,
        estimator=args.estimator or preset.estimator,
        lockin_bandwidth=args.lockin_bandwidth_hz,
        lockin_order=args.lockin_order,
        b_min=lo,
        b_max=hi,
        anti_windup=not args.no_anti_windup,
        every=args.control_every,
        piezo_frequency=args.piezo_frequency_hz,
        piezo_damping=args.piezo_damping,
        kp2=args.kp2,
        ki2=args.ki2,
        kii2=args.kii2,
        kd2=args.kd2,
        loss_ratio=args.loss_ratio,
    )


def _refuse_set_base(overrides):
    """``--set base=`` would be the absolute height: the command line speaks of height above the surface."""
    for text in overrides:
        if text.split("=", 1)[0].split("[", 1)[0].strip() == "base":
            raise ParameterError("--set", text, "--base-nm for the base (its height above the surface under the tip)")


def _check_plot_path(path):
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ParameterError("--plot", path, f"a file in an existing folder ({folder} does not exist)")


def _run_setup(args):
    """What `simulate` and `dynamics` read alike: float64 if asked, then (preset, mode, impact,
    params with the --set overrides, dt [s]), every value checked."""
    import jax

    from .params import apply_overrides

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    preset = get_preset(args.preset)
    mode = _choice("--mode", args.mode, MODES)
    impact = _choice("--impact", args.impact or preset.impact, IMPACTS)
    _check_plot_path(args.plot)
    params = apply_overrides(preset.params, list(args.set) + _noise_overrides(args))
    dt = _positive("--dt-ns", args.dt_ns)
    return preset, mode, impact, params, preset.dt if dt is None else dt * 1e-9


def _simulate(args) -> int:
    import jax

    from .engage import ENGAGE_PERIODS, engage, start_height
    from .estimate import check, estimate
    from .observables import summary
    from .presets import place_base
    from .progress import bar
    from .simulation import make_run, simulate_timed, tracking

    _refuse_set_base(args.set)
    preset, mode, impact, params, dt = _run_setup(args)
    control, spec = _loop(args, preset)
    start = args.start or ("engaged" if spec is not None else "rest")
    _choice("--start", start, (*STARTS, "engaged"))
    if start == "engaged" and spec is None:
        raise ParameterError("--start", start, "rest or free without a feedback loop (engaged needs --controller)")
    f_low = float(np.min(params.drive_frequency))
    if args.periods is not None and args.duration_us is not None:
        raise ParameterError("--duration-us", args.duration_us, "not together with --periods")
    duration_us = _positive("--duration-us", args.duration_us)
    periods = duration_us * 1e-6 * f_low if duration_us else (_positive("--periods", args.periods) or preset.periods)
    window = _positive("--window", args.window) or min(20.0, periods)
    duration = periods / f_low
    surface = _surface(args, args.surface or preset.surface, duration)
    height = preset.base_height if args.base_nm is None else args.base_nm * 1e-9
    if not math.isfinite(height):
        raise ParameterError("--base-nm", args.base_nm, "a finite height in nm above the surface under the tip")
    if height <= 0 and not args.allow_base_inside:
        raise ParameterError("--base-nm", height * 1e9, "a height > 0 nm above the surface under the tip (the base "
                             "would start inside the sample; --allow-base-inside runs it anyway)")  # fmt: skip
    params = place_base(params, surface, height)
    n_est = int(min(round(duration / dt), 2**62))
    records = int(min(max(n_est, 1), max(4000, 40 * periods), 20000))
    run = make_run(params, dt=dt, periods=periods, window=window, mode=mode, impact=impact,
                   start="rest" if start == "engaged" else start, x64=args.x64, records=records, loop=spec,
                   progress=not args.quiet)  # fmt: skip
    est = estimate(run, params.n_modes, params.n_tones)
    if args.dry_run:
        return _dry_run(args, est)
    check(est, flags="--periods/--duration-us/--dt-ns")
    initial = None
    if start == "engaged":
        eng = bar(int(round(ENGAGE_PERIODS / f_low / dt)), desc="engaging", unit="step", quiet=args.quiet)
        with tracking(eng):
            # the loop's offset b0 is the run's params.base, so engaging (over a flat at 0) starts
            # from it; the settled state, moved onto the first height, does not depend on the start
            initial = engage(params, control, spec, dt=dt, height=start_height(surface), mode=mode, impact=impact,
                             x64=args.x64, progress=not args.quiet)  # fmt: skip
        eng.close()
    progress = bar(run.n_steps, desc="simulate", unit="step", quiet=args.quiet)
    key = jax.random.key(args.seed) if (run.noise or run.start == "thermal") else None
    with tracking(progress):
        result, compile_s, wall = simulate_timed(params, surface, run, initial=initial, control=control, key=key)
    progress.update(run.n_steps - progress.n)
    progress.close()
    out = {
        "preset": preset.name,
        "mode": mode,
        "impact": impact,
        "start": start,
        "surface": args.surface or preset.surface,
        "periods": periods,
        "controller": args.controller,
        "estimator": None if run.loop is None else run.loop.estimator,
        "precision": run.dtype.__name__,
        "noise": list(run.noise),
        "seed": args.seed if key is not None else None,
    }
    out.update(summary(result, params, run, control=control))
    out["wall_s"] = wall  # the run itself; compiling it is reported apart
    out["compile_s"] = compile_s
    out["base_height_nm"] = height * 1e9
    out["base_nm"] = params.base * 1e9
    out["provenance"] = _provenance(args, params, dt_s=dt, periods=periods, window=window, mode=mode, impact=impact,
                                    start=start, surface=out["surface"], loop=_loop_record(control, spec))  # fmt: skip
    if args.json:
        print(json.dumps(out))
    else:
        _print_summary(out)
    if args.plot:
        from .plotting import plot_trajectory

        title = f"{preset.name}, {mode} mode, base {out['base_height_nm']:.2f} nm above the surface"
        if spec is not None:
            title = f"{preset.name}, {mode} mode, {args.controller.upper()} loop, {spec.estimator} estimator"
        setpoint = float(setpoint_nm(params, args.setpoint))
        plot_trajectory(result, params, run, args.plot, title=title, setpoint_nm=setpoint)
        _stamp(args.plot, out["provenance"])
        if not args.json:
            print(f"plot written to {args.plot}")
    return 0


def _dry_run(args, est) -> int:
    if getattr(args, "json", False):
        print(json.dumps({"dry_run": est.as_dict()}))
    else:
        print(f"afmjax {args.command} (dry run): {est.describe()}")
    return 0


def _provenance(args, params, **settings):
    from .provenance import provenance

    return provenance(argv=args.argv, params=params, **settings)


def _stamp(path, record):
    from .provenance import stamp_png

    stamp_png(path, record)


def _loop_record(control, spec):
    import dataclasses

    if spec is None:
        return None
    return dataclasses.asdict(spec) | {k: float(v) for k, v in dataclasses.asdict(control).items()}


def _image(args) -> int:
    import time

    from .estimate import check, estimate
    from .imaging import image_runs, sample, scan_image
    from .params import apply_overrides, replace
    from .progress import bar

    preset = get_preset(args.preset)
    mode = _choice("--mode", args.mode, MODES)
    if args.controller == "off":
        raise ParameterError("--controller", "off", "a controller: an image needs the feedback loop")
    smp = sample(args.sample, _positive("--size-um", args.size_um) * 1e-6)
    _check_plot_path(args.plot)
    _check_plot_path(args.npz)
    _refuse_set_base(args.set)
    height = preset.base_height if args.base_nm is None else args.base_nm * 1e-9
    if not (math.isfinite(height) and height > 0):
        raise ParameterError("--base-nm", args.base_nm, "a height > 0 nm above the surface where engaging starts")
    params = replace(apply_overrides(preset.params, args.set), base=height)  # engaging runs over a flat at 0
    _noiseless(params, "image")
    dt = _positive("--dt-ns", args.dt_ns) * 1e-9
    speed = _positive("--scan-speed-um-s", args.scan_speed_um_s) * 1e-6
    control, spec = _loop(args, preset)
    opts = dict(dt=dt, scan_speed=speed, lines=args.lines, pixels=args.pixels, warm_periods=args.warm_periods,
                lead_periods=args.lead_periods, mode=mode, impact=preset.impact)  # fmt: skip
    warm_run, run, _ = image_runs(params, smp, spec, **opts)
    est = estimate(run, params.n_modes, params.n_tones, trajectories=args.lines, slowdown=3.0)
    warm_est = estimate(warm_run, params.n_modes, params.n_tones)
    est = est._replace(seconds=est.seconds + warm_est.seconds)
    if args.dry_run:
        return _dry_run(args, est)
    check(est, flags="--lines/--pixels/--size-um/--scan-speed-um-s/--dt-ns", what="scan")
    bars = (bar(warm_run.n_steps, desc="engaging", unit="step", quiet=args.quiet),
            bar(run.n_steps, desc=f"{args.lines} lines", unit="step", quiet=args.quiet))  # fmt: skip
    t0 = time.perf_counter()
    im = scan_image(params, smp, control, spec, progress=bars, **opts)
    for b in bars:
        b.update(b.total - b.n)
        b.close()
    wall = time.perf_counter() - t0
    out = {
        "preset": preset.name,
        "sample": smp.name,
        "size_um": smp.size * 1e6,
        "lines": args.lines,
        "pixels": args.pixels,
        "scan_speed_um_s": args.scan_speed_um_s,
        "dt_s": dt,
        "base_height_nm": height * 1e9,
        "controller": args.controller,
        "estimator": spec.estimator,
        "topography_rmse_nm": im.topography_rmse_nm,
        "topography_offset_nm": im.offset_nm,
        "amplitude_error_mean_abs_nm": float(np.mean(np.abs(im.error))),
        "probe_loss_fraction": im.probe_loss_fraction,
        "wall_s": wall,
    }
    settings = dict(sample=smp.name, size_m=smp.size, lines=args.lines, pixels=args.pixels, scan_speed_m_s=speed,
                    dt_s=dt, warm_periods=args.warm_periods, lead_periods=args.lead_periods, mode=mode)  # fmt: skip
    out["provenance"] = _provenance(args, params, **settings, loop=_loop_record(control, spec))
    if args.npz:
        arrays = {k: np.asarray(v) for k, v in im._asdict().items()}
        np.savez(args.npz, **arrays, provenance=np.array(json.dumps(out["provenance"])))
    if args.plot:
        from .plotting import plot_image

        plot_image(im, args.plot, title=f"{preset.name}, {smp.name}, {args.scan_speed_um_s:g} um/s")
        _stamp(args.plot, out["provenance"])
    if args.json:
        images = {"topography_nm": im.topography, "truth_nm": im.truth, "amplitude_error_nm": im.error,
                  "tone_phase_deg": im.tone_phase_deg, "tone_amplitude_nm": im.tone_amplitude}  # fmt: skip
        print(json.dumps(out | {k: np.round(v, 5).tolist() for k, v in images.items()}))
    else:
        print(
            f"afmjax image: {smp.name} ({out['size_um']:g} um, {args.lines} x {args.pixels}) at "
            f"{args.scan_speed_um_s:g} um/s, {preset.name}, {args.controller.upper()} loop, {spec.estimator}"
        )
        print(
            f"  topography RMSE {im.topography_rmse_nm:.3f} nm (offset {im.offset_nm:.3f} nm removed), "
            f"mean |amplitude error| {out['amplitude_error_mean_abs_nm']:.3f} nm, "
            f"probe loss {im.probe_loss_fraction:.3f}; {wall:.1f} s"
        )
        for path in (args.plot, args.npz):
            if path:
                print(f"written: {path}")
    return 0


def _values(flag, text):
    """START:STOP:COUNT (evenly spaced, both ends included) or a comma list of numbers."""
    try:
        if ":" in text:
            a, b, n = text.split(":")
            n = int(n)
            if n < 1:
                raise ValueError
            vals = np.linspace(float(a), float(b), n).tolist()
        else:
            vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ParameterError(flag, text, "START:STOP:COUNT (COUNT >= 1) or V1,V2,... numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise ParameterError(flag, text, "finite numbers")
    if len(vals) > 10000:
        raise ParameterError(flag, text, "at most 10000 values")
    return vals


def _points_bar(total, args):
    """A bar over the points of a dynamics command and the tick the library calls per point."""
    from .progress import bar

    progress = bar(total, desc=f"dynamics {args.what}", unit="point", quiet=args.quiet)

    def tick(i, st):
        progress.set_postfix_str(st.regime, refresh=False)
        progress.update(i + 1 - progress.n)

    return progress, tick


def _dynamics(args) -> int:
    import time

    from . import dynamics as dyn
    from .estimate import estimate
    from .simulation import make_run

    preset, mode, impact, params, dt = _run_setup(args)
    _noiseless(params, "dynamics")
    periods = _positive("--periods", args.periods)
    window = _positive("--window", args.window)
    opts = dict(dt=dt, periods=periods, window=window, mode=mode, impact=impact, x64=args.x64)
    head = {"preset": preset.name, "mode": mode, "impact": impact, "dt_s": dt, "periods": periods, "window": window}
    control, spec = (None, None) if args.what == "approach" else _loop(args, preset)
    if args.what == "approach":
        n = 2 * (int(abs(args.to_nm - args.from_nm) / args.step_nm) + 1) if args.step_nm and args.step_nm > 0 else 0
    elif args.what == "bifurcation":
        vals = _values("--values", args.values)
        n = len(vals)
    else:
        xs, ys = _values("--x-values", args.x_values), _values("--y-values", args.y_values)
        n = len(xs) * len(ys)
    if args.dry_run:
        one = estimate(make_run(params, dt=dt, periods=periods, window=window, mode=mode, impact=impact,
                                x64=args.x64, loop=spec), params.n_modes, params.n_tones)  # fmt: skip
        return _dry_run(args, one._replace(trajectories=max(n, 1), seconds=one.seconds * max(n, 1)))
    progress, tick = _points_bar(n, args)
    t0 = time.perf_counter()
    if args.what == "approach":
        out = dyn.approach_retract(params, from_nm=args.from_nm, to_nm=args.to_nm, step_nm=args.step_nm,
                                   progress=tick, **opts)  # fmt: skip
        title = f"{preset.name}, {mode} mode: approach and retract"
        plot = lambda: plotting.plot_approach(out, args.plot, title=title)  # noqa: E731
    elif args.what == "bifurcation":
        out = dyn.bifurcation(params, args.parameter, vals, continued=not args.no_continuation, control=control,
                              loop=spec, progress=tick, **opts)  # fmt: skip
        title = f"{preset.name}, {mode} mode: bifurcation diagram"
        plot = lambda: plotting.plot_bifurcation(out, args.plot, title=title)  # noqa: E731
    else:
        out = dyn.regime_map(params, (args.x, xs), (args.y, ys), control=control, loop=spec, progress=tick,
                             **opts)  # fmt: skip
        title = f"{preset.name}, {mode} mode: regimes"
        plot = lambda: plotting.plot_regime_map(out, args.plot, title=title)  # noqa: E731
    progress.close()
    out = head | out | {"wall_s": time.perf_counter() - t0}
    out["provenance"] = _provenance(args, params, **head, loop=_loop_record(control, spec))
    if args.plot:
        from . import plotting

        plot()
        _stamp(args.plot, out["provenance"])
    if args.json:
        print(json.dumps(out))
    else:
        _print_dynamics(args.what, out)
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def _thermal(args) -> int:
    import jax

    from .estimate import check, estimate
    from .params import apply_overrides
    from .progress import bar
    from .thermal import fit_modes, spectrum_run, thermal_spectrum

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    preset = get_preset(args.preset)
    _check_plot_path(args.plot)
    _refuse_set_base(args.set)
    params = apply_overrides(preset.params, args.set)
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
        return _dry_run(args, est)
    check(est, flags="--batch/--segments", what="batch of trajectories")
    progress = bar(args.trajectories, desc="thermal", unit="trajectory", quiet=args.quiet)
    spectrum = thermal_spectrum(params, temperature=args.temperature, detector_noise=args.detector_noise_fm * 1e-15,
                                segments=args.segments, trajectories=args.trajectories, batch=batch, seed=args.seed,
                                x64=args.x64, bar=progress)  # fmt: skip
    progress.close()
    fits = fit_modes(spectrum, params)
    out = {
        "preset": preset.name,
        "temperature_k": args.temperature,
        "segments": spectrum.segments,
        "sample_rate_hz": spectrum.sample_rate,
        "resolution_hz": float(spectrum.frequency[1] - spectrum.frequency[0]),
        "modes": [fit.as_dict() for fit in fits],
        "provenance": _provenance(
            args, free, dt_s=run.dt, samples_per_segment=nperseg, trajectories=args.trajectories, seed=args.seed
        ),  # fmt: skip
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"thermal tune of {preset.name} at {args.temperature:g} K: {spectrum.segments} segments, "
              f"resolution {out['resolution_hz']:.3g} Hz")  # fmt: skip
        for i, fit in enumerate(fits):
            print(f"  mode {i}: f {fit.frequency_hz / 1e3:.4f} kHz (nominal {float(params.f[i]) / 1e3:.4f}), "
                  f"Q {fit.quality_factor:.4g} ({float(params.Q[i]):.4g}), k {fit.stiffness_n_m:.4g} N/m "
                  f"({float(params.k[i]):.4g}), <z^2> {fit.variance_nm2:.4g} nm^2")  # fmt: skip
    if args.plot:
        from .plotting import plot_thermal

        plot_thermal(spectrum, fits, args.plot, title=f"thermal tune, {preset.name} at {args.temperature:g} K")
        _stamp(args.plot, out["provenance"])
        if not args.json:
            print(f"plot written to {args.plot}")
    return 0


def _reproduce(args) -> int:
    import time

    from .progress import bar
    from .reproduce import FIGURES, reproduce

    names = None if args.figures is None else [n.strip() for n in args.figures.split(",") if n.strip()]
    if names is not None and (not names or any(n not in FIGURES for n in names)):
        raise ParameterError("--figures", args.figures, f"comma list of {', '.join(FIGURES)}")
    parent = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(parent):
        raise ParameterError("--out", args.out, f"a folder inside an existing one ({parent} does not exist)")
    t0 = time.perf_counter()
    todo = names or list(FIGURES)
    progress = bar(len(todo), desc="reproduce", unit="figure", quiet=args.quiet)
    numbers = reproduce(args.out, figures=names, progress=progress, provenance=_provenance(args, None, figures=todo))
    progress.close()
    if args.json:
        print(json.dumps({"out": args.out, "figures": numbers, "wall_s": time.perf_counter() - t0}))
    else:
        print(f"afmjax reproduce: {len(numbers)} figures in {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _print_dynamics(what, out):
    print(f"afmjax dynamics {what}: preset {out['preset']}, {out['mode']} mode, {out['wall_s']:.1f} s")
    if what == "approach":
        print("  branch    b [nm]   A [nm]  phase [deg]  min l [nm]  F_peak [nN]  E_dis [aJ]  regime")
        for branch in ("approach", "retract"):
            for r in out[branch]:
                print(f"  {branch:8s} {r['base_nm']:7.2f} {r['amplitude_nm']:8.3f} {r['phase_deg']:11.2f} "
                      f"{r['min_distance_nm']:11.3f} {r['peak_force_nN']:12.3f} "
                      f"{r['dissipated_energy_aJ_per_period']:11.4f}  {r['regime']}")  # fmt: skip
    elif what == "bifurcation":
        print(f"  {out['parameter']:>14s}  regime      distinct strobe values")
        for v, reg, s in zip(out["values"], out["regimes"], out["strobe_nm"], strict=True):
            print(f"  {v:14.6g}  {reg:10s}  {len(np.unique(np.round(s, 3)))}")
    else:
        print(f"  rows: {out['y']} (top to bottom), columns: {out['x']} = {out['x_values'][0]:.4g} .. "
              f"{out['x_values'][-1]:.4g}")  # fmt: skip
        short = {"free": "free", "chaotic": "chaos", "aperiodic": "aper", "probe-loss": "lost", "diverged": "div"}
        for v, row, per in zip(out["y_values"], out["regimes"], out["periods"], strict=True):
            print(f"  {v:12.6g}  " + " ".join(f"{short.get(r, f'P{n}'):>5s}" for r, n in zip(row, per, strict=True)))


def _print_summary(o):
    print(f"afmjax simulate: preset {o['preset']}, {o['mode']} mode, impact {o['impact']}, start {o['start']}")
    print(
        f"  {o['steps']} steps of {o['dt_s'] * 1e9:.3g} ns ({o['precision']}) in {o['wall_s']:.2f} s "
        f"(+ {o['compile_s']:.1f} s compiling)"
    )
    print(f"  base {o['base_height_nm']:.3f} nm above the surface at the start (b = {o['base_nm']:.3f} nm in the "
          f"sample's frame); window {o['window_periods']:.1f} periods")  # fmt: skip
    print(
        f"  amplitude (half peak-to-peak) {o['amplitude_nm']:.4f} nm, mean deflection {o['mean_deflection_nm']:.4f} nm"
    )
    for k, t in enumerate(o["tones"]):
        print(
            f"  tone {k + 1}: {t['frequency_hz'] / 1e3:.3f} kHz  amplitude {t['amplitude_nm']:.4f} nm  "
            f"phase {t['phase_deg']:.2f} deg"
        )
    for i, m in enumerate(o["modes"]):
        print(f"  mode {i + 1}: amplitude {m['amplitude_nm']:.4f} nm  phase {m['phase_deg']:.2f} deg")
    print(f"  min tip-sample distance {o['min_distance_nm']:.4f} nm, peak force {o['peak_force_nN']:.4g} nN")
    print(
        f"  impacts {o['impacts_per_period']:.3f} per period, mean speed {o['impact_speed_mean_m_s']:.4g} m/s; "
        f"dissipated {o['dissipated_energy_aJ_per_period']:.4g} aJ per period"
    )
    if "base_final_nm" in o:
        print(
            f"  loop: base {o['base_final_nm']:.3f} nm at the end, amplitude estimate "
            f"{o['amplitude_estimate_final_nm']:.4f} nm; ISE {o['amplitude_error_ise_nm2_s']:.4g} nm^2 s, "
            f"IAE {o['amplitude_error_iae_nm_s']:.4g} nm s, topography RMSE {o['topography_rmse_nm']:.4f} nm, "
            f"probe loss {o['probe_loss_fraction']:.3f}"
        )


# how `presets` shows each field: (label, unit, scale from SI)
_SHOWN = {
    "k": ("stiffness k", "N/m", 1.0),
    "f": ("resonance f", "kHz", 1e-3),
    "Q": ("quality factor Q", "", 1.0),
    "drive_frequency": ("drive frequency", "kHz", 1e-3),
    "drive_amplitude": ("free amplitude A_f", "nm", 1e9),
    "drive_phase": ("drive phase", "deg", 180.0 / math.pi),
    "H": ("Hamaker constant H", "zJ", 1e21),
    "R": ("tip radius R", "nm", 1e9),
    "a0": ("intermolecular distance a0", "nm", 1e9),
    "E_tip": ("tip modulus", "GPa", 1e-9),
    "nu_tip": ("tip Poisson ratio", "", 1.0),
    "E_sample": ("sample modulus", "GPa", 1e-9),
    "nu_sample": ("sample Poisson ratio", "", 1.0),
    "restitution": ("restitution r", "", 1.0),
    "contact_time": ("smooth contact time", "ns", 1e9),
    "q_gain": ("Q-control gain", "", 1.0),
    "q_delay": ("Q-control delay", "us", 1e6),
    "eta": ("contact viscosity eta", "Pa s", 1.0),
    "temperature": ("temperature", "K", 1.0),
    "detector_noise": ("detector noise", "fm/sqrt(Hz)", 1e15),
    "mass": ("modal mass", "ng", 1e12),
}


def _shown(value, scale):
    values = value if isinstance(value, list) else [value]
    text = ", ".join(f"{v * scale:.5g}" for v in values)
    return f"[{text}]" if isinstance(value, list) and len(values) > 1 else text


def _presets(args) -> int:
    from .params import params_to_dict

    if args.json:
        data = {
            name: {
                "description": p.description,
                "dt_s": p.dt,
                "periods": p.periods,
                "surface": p.surface,
                "impact": p.impact,
                "estimator": p.estimator,
                "base_height_m": p.base_height,
                "params": {k: v for k, v in params_to_dict(p.params).items() if k != "base"},
            }
            for name, p in PRESETS.items()
        }
        print(json.dumps(data, indent=2))
        return 0
    for name, p in PRESETS.items():
        print(f"{name}: {p.description}")
        print(f"  run: dt {p.dt * 1e9:g} ns, {p.periods:g} periods, surface {p.surface}, impact {p.impact}, "
              f"loop estimator {p.estimator}")  # fmt: skip
        print(f"  base height: {p.base_height * 1e9:.4g} nm above the surface under the tip (--base-nm)")
        fields = params_to_dict(p.params)
        for field, value in fields.items():
            if field in _SHOWN:
                label, unit, scale = _SHOWN[field]
                print(f"  {label:28s} {_shown(value, scale)} {unit}".rstrip())
        print(f"  {'force model':28s} {fields['force_model']}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for the provenance records
    with interrupt.watch():
        return _dispatch(args)


def _dispatch(args) -> int:
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "image":
            return _image(args)
        if args.command == "dynamics":
            return _dynamics(args)
        if args.command == "reproduce":
            return _reproduce(args)
        if args.command == "thermal":
            return _thermal(args)
        return _presets(args)
    except ParameterError as exc:
        print(f"afmjax: error: {exc}", file=sys.stderr)
        return 2
    except SimulationDiverged as exc:
        print(f"afmjax: {exc}", file=sys.stderr)
        return 3
    except BrokenPipeError:  # output piped into `head` and closed: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        return interrupt.report()


if __name__ == "__main__":
    sys.exit(main())
