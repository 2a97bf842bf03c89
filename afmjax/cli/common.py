"""What the commands share: their common flags, the checks of flag values, provenance and plots.

Every check raises `afmjax.ParameterError` naming the flag, which `afmjax.cli.app` turns into
one line and exit status 2.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from ..errors import ParameterError
from ..presets import PRESETS, get_preset
from ..run import IMPACTS, MODES

__all__ = [
    "DEFAULT_SURFACE_LENGTH_UM",
    "add_instrument_flags",
    "instrument_params",
    "add_output_flags",
    "long_flags",
    "add_noise_flags",
    "noise_overrides",
    "noiseless",
    "add_loop_flags",
    "choice",
    "positive",
    "surface_from_flags",
    "loop_from_flags",
    "loop_from_file",
    "adopt_loop_preset",
    "refuse_set_base",
    "check_plot_path",
    "run_setup",
    "dry_run",
    "provenance_of",
    "stamp",
    "loop_record",
    "values",
]

DEFAULT_SURFACE_LENGTH_UM = 1.0


def add_instrument_flags(p, *, preset_default: str = "tapping"):
    """``--preset``, ``--params FILE`` and ``--set FIELD=VALUE`` (repeatable): the cantilever and
    sample, in that order of precedence (`instrument_params`)."""
    p.add_argument(
        "--preset", default=preset_default, help=f"parameter set: {', '.join(PRESETS)} (default {preset_default})"
    )
    p.add_argument(
        "--params",
        metavar="FILE",
        help="a TOML or JSON file of parameter fields (SI), or the output of `afmjax thermal --json` (its "
        "fitted f, Q, k); applied to the preset, before --set",
    )
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a field (SI)")


def instrument_params(args, preset, extra=()):
    """The preset's parameters with ``--params FILE``, then every ``--set`` (and the parsed
    overrides ``extra``) applied and validated."""
    from ..params import apply_overrides, read_params

    params = preset.params if getattr(args, "params", None) is None else read_params(args.params, preset.params)
    return apply_overrides(params, list(args.set) + list(extra))


def add_output_flags(p, *, plot: str = "save the plot (PNG)"):
    """``--plot FILE`` and ``--json``."""
    p.add_argument("--plot", metavar="FILE", help=plot)
    p.add_argument("--json", action="store_true", help="print one JSON object")


def long_flags(p, *, dry_run=True):
    """``--quiet`` (no progress bars) and, unless ``dry_run`` is False, ``--dry-run``."""
    p.add_argument("--quiet", action="store_true", help="no progress bar (stderr)")
    if dry_run:
        p.add_argument("--dry-run", action="store_true", help="print the run's steps, memory and time; run nothing")


def add_noise_flags(p):
    """``--temperature``, ``--detector-noise-fm`` and ``--seed``: the noise of a run (off by default)."""
    g = p.add_argument_group("noise (off by default)")
    g.add_argument("--temperature", type=float, help="thermal force on every mode at this temperature [K] (0: off)")
    g.add_argument(
        "--detector-noise-fm",
        type=float,
        help="white noise [fm/sqrt(Hz)] on the deflection the feedback loop reads (0: off)",
    )
    g.add_argument("--seed", type=int, default=0, help="random seed of the noise (default 0)")


def noise_overrides(args):
    """--temperature / --detector-noise-fm as --set overrides (checked as every field is)."""
    out = []
    if getattr(args, "temperature", None) is not None:  # commands without the noise flags: none
        out.append(("temperature", None, [args.temperature]))
    if getattr(args, "detector_noise_fm", None) is not None:
        out.append(("detector_noise", None, [args.detector_noise_fm * 1e-15]))
    return out


def noiseless(params, command):
    """Refuse noise where ``command`` does not draw it (its runs have no random keys)."""
    for name in ("temperature", "detector_noise"):
        value = float(getattr(params, name))
        if value > 0:
            raise ParameterError(
                f"--set {name}",
                value,
                f"0: `afmjax {command}` runs without noise (simulate, "
                "thermal, and tune/sweep --replica-noise thermal draw it)",
            )


def add_loop_flags(loop):
    """The feedback loop's flags (controller, gains, set-point, estimator, actuator, hybrid) on ``loop``."""
    loop.add_argument(
        "--loop",
        metavar="FILE",
        help="a loop file (afmjax tune --out writes DIR/loop.toml): its controller, gains, detector, Q-control "
        "and instrument fields replace the loop flags below",
    )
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
    loop.add_argument(
        "--feedforward",
        action="store_true",
        help="line-to-line feedforward: each scan line learns a base profile from the last (images, sequential)",
    )
    loop.add_argument("--ff-gain", type=float, default=None, help="feedforward learning gain [-] (default 0.2)")
    loop.add_argument("--ff-lead-us", type=float, default=None, help="feedforward lead [us] (default 0)")
    loop.add_argument(
        "--ff-bandwidth-hz", type=float, default=None, help="feedforward profile low-pass [Hz], 0 none (default 20e3)"
    )


def choice(name, value, allowed):
    """``value`` if it is one of ``allowed``, else a `ParameterError` naming ``name``."""
    if value not in allowed:
        raise ParameterError(name, value, f"one of {', '.join(allowed)}")
    return value


def positive(name, value):
    """``value`` if it is None or a finite number > 0, else a `ParameterError` naming ``name``."""
    if value is None:
        return None
    if not (math.isfinite(value) and value > 0):
        raise ParameterError(name, value, "a finite number > 0")
    return value


def measured_sample(path, args):
    """The measured image ``path`` as a `Sample` read with the flags ``--channel``, ``--level``,
    ``--pixel-nm`` and ``--size-um`` (`afmjax.read_sample`); its errors name those flags."""
    from ..specimen import read_sample

    pixel = positive("--pixel-nm", args.pixel_nm)
    size = positive("--size-um", args.size_um)
    try:
        return read_sample(path, channel=args.channel, level=args.level, pixel_nm=pixel, size_um=size)
    except ParameterError as err:
        flag = {"sample": "--sample", "channel": "--channel", "level": "--level", "pixel_nm": "--pixel-nm"}
        raise ParameterError(flag.get(err.name, err.name), err.value, err.allowed) from None


def add_measured_flags(p):
    """The flags of how a measured image is read: ``--channel``, ``--level``, ``--pixel-nm``."""
    p.add_argument("--channel", default=None, help="a measured image's channel (default: its height channel)")
    p.add_argument(
        "--level",
        default="plane+rows",
        help="a measured image's levelling: plane+rows (default: the tilt, then each row's median), plane, rows, none",
    )
    p.add_argument("--pixel-nm", type=float, help="a measured image's pixel size [nm] (default: the file's)")


def surface_from_flags(args, name, duration_s):
    """The surface ``name`` (or ``profile:FILE.csv``) at the flags' length and scan speed; without a
    speed it spans the run of ``duration_s`` [s]."""
    import dataclasses

    from .. import surfaces

    length = positive("--surface-length-um", args.surface_length_um) * 1e-6
    speed_um_s = args.scan_speed_um_s
    if speed_um_s is not None and not (math.isfinite(speed_um_s) and speed_um_s >= 0):
        raise ParameterError("--scan-speed-um-s", speed_um_s, "a finite speed >= 0")
    speed = length / duration_s if speed_um_s is None else speed_um_s * 1e-6
    if name.startswith("profile:"):
        return dataclasses.replace(surfaces.read_profile(name.split(":", 1)[1]), scan_speed=speed)
    return surfaces.named_surface(name, length, scan_speed=speed)


def adopt_loop_preset(args, files):
    """Set ``args.preset`` to the preset the loop ``files`` were tuned on: their changed fields are
    relative to it, so applied to another preset they would describe another instrument. A
    ``--preset`` given that differs from the files' is refused, as are files of two presets."""
    from ..loopfile import read_loop

    presets = {read_loop(f).preset for f in files} - {None}
    if len(presets) > 1:
        raise ParameterError("--compare", ",".join(files), f"loop files of one preset (these name {sorted(presets)})")
    if not presets:
        return
    (preset,) = presets
    given = any(a == "--preset" or a.startswith("--preset=") for a in getattr(args, "argv", []))
    if given and args.preset != preset:
        raise ParameterError(
            "--preset", args.preset, f"{preset}, the preset the loop file was tuned on (or leave it out)"
        )
    args.preset = preset


def loop_from_file(args, params):
    """(params, Control, LoopSpec) of ``--loop FILE`` on ``params`` (`afmjax.loopfile`)."""
    from ..loopfile import loop_instrument, read_loop

    return loop_instrument(read_loop(args.loop), params, path=args.loop)


def loop_from_flags(args, preset):
    """(Control, LoopSpec) from the loop flags, or (None, None) with --controller off."""
    from ..loop import make_control

    if getattr(args, "loop", None):
        raise ParameterError("--loop", args.loop, "afmjax simulate or image (here the loop flags set the loop)")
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
        feedforward=args.feedforward,
        ff_gain=args.ff_gain,
        ff_lead=None if args.ff_lead_us is None else args.ff_lead_us * 1e-6,
        ff_bandwidth=args.ff_bandwidth_hz,
    )


def refuse_set_base(overrides):
    """``--set base=`` would be the absolute height: the command line speaks of height above the surface."""
    for text in overrides:
        if text.split("=", 1)[0].split("[", 1)[0].strip() == "base":
            raise ParameterError("--set", text, "--base-nm for the base (its height above the surface under the tip)")


def check_plot_path(path):
    """Refuse an output file whose folder does not exist (before the run, not after it)."""
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ParameterError("--plot", path, f"a file in an existing folder ({folder} does not exist)")


def run_setup(args):
    """What `simulate` and `dynamics` read alike: float64 if asked, then (preset, mode, impact,
    params with the --set overrides, dt [s]), every value checked."""
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    preset = get_preset(args.preset)
    mode = choice("--mode", args.mode, MODES)
    impact = choice("--impact", args.impact or preset.impact, IMPACTS)
    check_plot_path(args.plot)
    params = instrument_params(args, preset, noise_overrides(args))
    dt = positive("--dt-ns", args.dt_ns)
    return preset, mode, impact, params, preset.dt if dt is None else dt * 1e-9


def dry_run(args, est) -> int:
    """Print what a run would cost (`afmjax.estimate`) and run nothing."""
    if getattr(args, "json", False):
        print(json.dumps({"dry_run": est.as_dict()}))
    else:
        print(f"afmjax {args.command} (dry run): {est.describe()}")
    return 0


def provenance_of(args, params, **settings):
    """The provenance record of a command: its argv, the parameters and ``settings``."""
    from ..provenance import provenance

    return provenance(argv=args.argv, params=params, **settings)


def stamp(path, record):
    """Write the provenance ``record`` into the PNG at ``path``."""
    from ..provenance import stamp_png

    stamp_png(path, record)


def loop_record(control, spec):
    """The loop's settings as plain values for the provenance (None without a loop)."""
    import dataclasses

    if spec is None:
        return None
    return dataclasses.asdict(spec) | {k: float(v) for k, v in dataclasses.asdict(control).items()}


def values(flag, text):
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
