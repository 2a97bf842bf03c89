"""What ``afmjax tune`` and ``afmjax sweep`` share: the tuning problem's flags and their checks."""

from __future__ import annotations

import dataclasses

import numpy as np

import afmjax as aj
from afmjax.cli import common

from ..calibration import SIZES
from ..problem import instrument, problem_dict
from ..specimen import SCAN_LINES

__all__ = [
    "TUNABLE_FORMS",
    "add_problem_flags",
    "parse_range",
    "parse_start",
    "problem_from_flags",
    "problem_record",
    "tracking_estimate",
    "split_surfaces",
]

TUNABLE_FORMS = ("pi", "pid", "pii", "piid")
DEFAULT_PERIODS = 600.0


def add_problem_flags(p, *, lines: int = 1, envelope: bool = True):
    """The flags that define the tuning problem (`tuning.make_problem`); ``lines``: the default of
    ``--lines``; ``envelope``: offer ``--envelope`` (what tuners select on; a sweep selects nothing)."""
    common.add_instrument_flags(p)
    p.add_argument(
        "--surfaces",
        default=None,
        help="calibration surfaces, comma separated: flat, ramp[:HEIGHT_NM], square[:HEIGHT_NM,PITCH_UM], "
        "step[:HEIGHT_NM], sine[:HEIGHT_NM,PITCH_UM] or profile:FILE.csv (x_m,h_m) (default flat,ramp,square: "
        "5 nm features, a 10 nm ramp, two square periods over the line)",
    )
    p.add_argument("--controller", default="pi", help="pi (default), pid, pii or piid")
    p.add_argument("--estimator", default="lockin", help="ideal, peak, lockin (default) or sync")
    p.add_argument("--setpoint", type=float, default=0.9, help="A_r / A_f, in (0, 1) (default 0.9)")
    p.add_argument(
        "--periods",
        type=float,
        default=None,
        help="tracking run length [drive periods] (default 600, or the time --line-um takes at --scan-speed-um-s)",
    )
    p.add_argument("--scan-speed-um-s", type=float, default=None, help="tip speed along the line [um/s] (default 1000)")
    p.add_argument(
        "--line-um",
        type=float,
        default=None,
        help="the scan line the surfaces are laid over [um] (default: what the run covers at the scan speed)",
    )
    p.add_argument(
        "--lines",
        type=int,
        default=lines,
        help="scan each surface as N lines in order, trace then retrace, the loop's state carried on, judged on the "
        f"lines after the first; the loop then has line-to-line feedforward (zn-ff, grad-ff) (default {lines}; 1: "
        "one trace from the engaged state)",
    )
    p.add_argument(
        "--line-shift-nm",
        type=float,
        default=None,
        help="how far the features move along the line from one line to the next [nm] (default 0.5 %% of the line)",
    )
    if envelope:
        p.add_argument(
            "--envelope",
            default="auto",
            help="SPEED,HEIGHT (factors >= 1): the tuners also select on every surface scanned SPEED x faster with its "
            "features HEIGHT x higher, so that the loop holds over the range you scan in; off: the problem alone "
            "(default auto: 1.5,1.3 over several lines, where a learned feedforward ties a loop to one speed; off "
            "over one line)",
        )
        p.add_argument(
            "--family",
            default="auto",
            help="the specimens the tuners select on: every run its own draw of the calibration shapes, "
            "AXIS=LOW:HIGH,... over height (a factor), pitch (a factor), edge (a fraction of the pitch), drift "
            "(a fraction of the line per line, either way), speed (a factor), jitter (each line's heights times "
            "its own factor in 1 +- j, as particles change from line to line), surge (a factor on the heights "
            "of the run's later half of lines: the specimen changes within the run) and scatter (those later lines' "
            "heights each times its own factor in 1 +- s: the lines stop repeating); off: the shapes as given "
            "(default auto: height=0.6:1.3,pitch=0.8:1.25,edge=0.005:0.03,drift=0:0.01,speed=0.7:1.5,jitter=0,"
            "surge=1,scatter=0 over several lines of named shapes, beside the envelope's corner; off over one line)",
        )
    p.add_argument("--dt-ns", type=float, default=8.0, help="time step [ns] (default 8)")
    p.add_argument("--robust", default="mean", help="mean or worst over the surfaces (default mean)")
    p.add_argument(
        "--objective",
        default=None,
        help="what the tuners minimise per surface: ise (the amplitude error's, the default on calibration lines) or "
        "topography (the squared topography RMSE, what the image shows; the default with --sample, where the tip "
        "leaves tall features and the amplitude error is capped while it is off)",
    )
    p.add_argument(
        "--replica-noise",
        default="instrument",
        help="what makes replicas differ: instrument (default: the thermal force and the detector's noise, "
        "streams of each replica's own), thermal (the thermal force alone) or offset (no noise, the engaged "
        "deflection moved 1e-3 nm per replica)",
    )
    p.add_argument("--temperature", type=float, default=300.0, help="[K] of noisy replicas (default 300)")
    p.add_argument(
        "--replica-detector-fm",
        type=float,
        default=100.0,
        help="the detector's white deflection noise of instrument replicas [fm/sqrt(Hz)] (default 100, "
        "a commercial optical lever; a low-noise one reaches 17)",
    )
    p.add_argument(
        "--drive-limit",
        type=float,
        default=10.0,
        help="the most Q-control may raise the dither drive, as a factor on the drive without it; it sets "
        "the lowest Q_eff (default 10)",
    )
    p.add_argument(
        "--impact",
        default=None,
        help="the contact law: reset (the impact law: contact as an impulse) or none (contact forces resolved, "
        "what --max-force-nn bounds); default: the preset's",
    )
    p.add_argument(
        "--q-effective",
        type=float,
        default=None,
        help="Q-control at this effective Q_1 for every method, the drive raised so that A_f and A_r "
        "stay (default: off; method grad-q tunes it)",
    )
    p.add_argument(
        "--own-estimate",
        action="store_true",
        help="take the error (ISE) from each loop's own amplitude estimate, not from the fixed 20 kHz "
        "reference lock-in (the default: a loop cannot lower its measured error by smoothing its "
        "estimate)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars (stderr)")


def add_sample_flags(p):
    """The flags of a problem made from measured images (`tuning.specimen.sample_problem`)."""
    p.add_argument(
        "--sample",
        help="tune on measured images instead of calibration surfaces, FILE[,FILE] (the formats of afmjax image "
        "--sample, one scan size): --scan-lines lines over each, in blocks of --lines scanned in order; every other "
        "block selected on, the rest held out",
    )
    common.add_measured_flags(p)
    p.add_argument("--size-um", type=float, help="a measured image's width [um] (default: the file's)")
    p.add_argument(
        "--scan-lines",
        type=int,
        default=None,
        help=f"lines scanned over each measured image, a multiple of --lines (default {SCAN_LINES})",
    )


def parse_range(flag, text):
    """``MIN,MAX`` with 0 < MIN < MAX."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise aj.ParameterError(flag, text, "MIN,MAX") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise aj.ParameterError(flag, text, "0 < MIN < MAX")
    return lo, hi


def parse_start(text):
    """--start: 'KP,KI' or 'NAME=VALUE,...' over any numeric loop setting (kp, ki, kii, kd,
    lockin_bandwidth, setpoint, ...), each tuned in log space from that positive value."""
    from afmjax.loop import Control

    from ..objective import INSTRUMENT

    fields = {f.name for f in dataclasses.fields(Control)} | set(INSTRUMENT)
    if "=" not in text:
        kp, ki = parse_range("--start", text) if text.count(",") == 1 else (None, None)
        if kp is None:
            raise aj.ParameterError("--start", text, "KP,KI or NAME=VALUE,...")
        return {"kp": kp, "ki": ki}
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        if name not in fields:
            raise aj.ParameterError(
                "--start", name, f"a loop setting or q_effective: one of {', '.join(sorted(fields))}"
            )
        try:
            out[name] = float(value)
        except ValueError:
            raise aj.ParameterError("--start", item, "NAME=VALUE with a number") from None
        if not (np.isfinite(out[name]) and out[name] > 0):
            raise aj.ParameterError("--start", item, "a positive starting value (tuned in log space)")
    return out


def problem_from_flags(args):
    """The `tuning.Problem` of the problem flags, every value checked."""
    from ..problem import make_problem

    if getattr(args, "sample", None):
        return _sample_problem(args)
    if getattr(args, "scan_lines", None) is not None:
        raise aj.ParameterError("--scan-lines", args.scan_lines, "lines over a measured image: with --sample")
    surfaces = split_surfaces("flat,ramp,square" if args.surfaces is None else args.surfaces)
    params = _checked_instrument(args)
    speed = common.positive("--scan-speed-um-s", args.scan_speed_um_s)
    line = common.positive("--line-um", args.line_um)
    periods = common.positive("--periods", args.periods)
    f_low = float(np.min((params or aj.get_preset(args.preset).params).drive_frequency))
    if periods is None:  # the line at the scan speed, or the default run
        periods = line / speed * f_low if (line and speed) else DEFAULT_PERIODS
    if line and not speed:  # the run spans the line
        speed = line / (periods / f_low)
    extra = {} if speed is None else {"scan_speed": speed * 1e-6}
    fields = _common_fields(args, params)
    fields["family"] = _family(args, surfaces)
    return make_problem(
        surfaces=surfaces,
        periods=periods,
        line_length=None if line is None else line * 1e-6,
        line_shift=None if args.line_shift_nm is None else args.line_shift_nm * 1e-9,
        **fields,
        **extra,
    )


def _family(args, surfaces):
    """``--family`` (`tuning.family.parse_family`); 'auto' is off where a surface is a profile file."""
    from ..family import parse_family

    text = getattr(args, "family", "off")
    if text == "auto" and any(s.startswith("profile") for s in surfaces):
        return None
    return parse_family(text, args.lines)


def _checked_instrument(args):
    """The flags' instrument (None: the preset's), every instrument and loop flag checked."""
    preset = aj.get_preset(args.preset)
    common.refuse_set_base(args.set)
    params = common.instrument_params(args, preset) if (args.params or args.set) else None
    if args.controller not in TUNABLE_FORMS:
        raise aj.ParameterError("--controller", args.controller, f"one of {', '.join(TUNABLE_FORMS)}")
    if args.robust not in ("mean", "worst"):
        raise aj.ParameterError("--robust", args.robust, "mean or worst")
    common.positive("--dt-ns", args.dt_ns)
    from ..problem import REPLICA_NOISE

    if args.replica_noise not in REPLICA_NOISE:
        raise aj.ParameterError("--replica-noise", args.replica_noise, f"one of {', '.join(REPLICA_NOISE)}")
    if not (np.isfinite(args.temperature) and args.temperature > 0):
        raise aj.ParameterError("--temperature", args.temperature, "a temperature > 0 K")
    if not (np.isfinite(args.replica_detector_fm) and args.replica_detector_fm >= 0):
        raise aj.ParameterError("--replica-detector-fm", args.replica_detector_fm, "a density >= 0 fm/sqrt(Hz)")
    if not (np.isfinite(args.drive_limit) and args.drive_limit >= 1):
        raise aj.ParameterError("--drive-limit", args.drive_limit, "a factor >= 1 on the drive without Q-control")
    if args.q_effective is not None and not (np.isfinite(args.q_effective) and args.q_effective > 0):
        raise aj.ParameterError("--q-effective", args.q_effective, "an effective quality factor > 0")
    if not 0 < args.setpoint < 1:
        raise aj.ParameterError("--setpoint", args.setpoint, "A_r / A_f in (0, 1)")
    if args.impact is not None:
        common.choice("--impact", args.impact, aj.run.IMPACTS)
    return params


def _common_fields(args, params) -> dict:
    """The `tuning.Problem` fields that calibration lines and measured images share."""
    from ..problem import OBJECTIVES

    objective = args.objective or ("topography" if getattr(args, "sample", None) else "ise")
    common.choice("--objective", objective, OBJECTIVES)
    return dict(
        objective=objective,
        envelope=parse_envelope(getattr(args, "envelope", "off"), args.lines),
        impact=args.impact,
        preset=args.preset,
        params=params,
        form=args.controller,
        estimator=args.estimator,
        setpoint=args.setpoint,
        dt=args.dt_ns * 1e-9,
        q_effective=args.q_effective,
        drive_limit=args.drive_limit,
        reference=not args.own_estimate,
        lines=args.lines,
    )


def _sample_problem(args):
    """``--sample``: the problem of the measured images' row blocks (`tuning.specimen.sample_problem`)."""
    from ..specimen import sample_problem

    for flag, value in (
        ("--surfaces", args.surfaces),
        ("--periods", args.periods),
        ("--line-um", args.line_um),
        ("--line-shift-nm", args.line_shift_nm),
        ("--family", None if getattr(args, "family", "auto") in ("auto", "off") else args.family),
    ):
        if value is not None:
            raise aj.ParameterError(flag, value, "left out with --sample (the images give the lines and their width)")
    params = _checked_instrument(args)
    if args.lines < 2:
        raise aj.ParameterError("--lines", args.lines, "at least 2 lines per block with --sample (scanned in order)")
    scan_lines = SCAN_LINES if args.scan_lines is None else args.scan_lines
    if not (scan_lines >= 2 * args.lines and scan_lines % args.lines == 0):
        raise aj.ParameterError(
            "--scan-lines", scan_lines, f"a multiple of --lines {args.lines}, at least two blocks ({2 * args.lines})"
        )
    speed = common.positive("--scan-speed-um-s", args.scan_speed_um_s)
    files = [f for f in args.sample.split(",") if f]
    samples = [common.measured_sample(f, args) for f in files]
    try:
        return sample_problem(
            samples,
            scan_lines=scan_lines,
            scan_speed=(1000.0 if speed is None else speed) * 1e-6,
            **_common_fields(args, params),
        )
    except aj.ParameterError as err:
        raise aj.ParameterError("--sample" if err.name == "sample" else err.name, err.value, err.allowed) from None


def parse_envelope(text, lines):
    """``--envelope``: 'auto' (`tuning.problem.ENVELOPE` over several lines, off over one), 'off'
    or 'SPEED,HEIGHT' with each factor >= 1."""
    from ..problem import ENVELOPE

    if text == "auto":
        return ENVELOPE if lines > 1 else None
    if text == "off":
        return None
    try:
        speed, height = (float(v) for v in text.split(","))
    except ValueError:
        raise aj.ParameterError("--envelope", text, "SPEED,HEIGHT (factors >= 1), auto or off") from None
    if not all(np.isfinite(v) and v >= 1 for v in (speed, height)):
        raise aj.ParameterError("--envelope", text, "SPEED,HEIGHT with each factor >= 1")
    return (speed, height)


def split_surfaces(text):
    """``--surfaces``: specs separated by commas, a spec's sizes too (``square:5,0.5,flat`` is
    ``square:5,0.5`` then ``flat``: a number continues the spec before while it takes more)."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        if out and _is_number(item) and _takes_more(out[-1]):
            out[-1] = f"{out[-1]},{item}"
        else:
            out.append(item)
    return tuple(out)


def _takes_more(spec):
    name, _, rest = spec.partition(":")
    return bool(rest) and len(rest.split(",")) < SIZES.get(name, 0)


def _is_number(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


def problem_record(problem, args):
    """The problem as the JSON outputs record it."""
    noise = {"replica_noise": args.replica_noise}
    if args.replica_noise != "offset":
        noise["temperature_k"] = args.temperature
    if args.replica_noise == "instrument":
        noise["detector_noise_fm_per_rthz"] = args.replica_detector_fm
    return problem_dict(problem) | {"robust": args.robust} | noise


def tracking_estimate(problem, trajectories):
    """`afmjax.estimate.estimate` of one batch of ``trajectories`` tracking runs of ``problem``."""
    from afmjax.estimate import estimate
    from afmjax.loop import make_control

    from ..problem import tracking_run

    params = instrument(problem)
    _, spec = make_control(problem.form, estimator=problem.estimator)
    est = estimate(tracking_run(problem, params, spec), params.n_modes, params.n_tones, trajectories=trajectories)
    if problem.lines == 1:
        return est
    scans = 2 * problem.lines  # trace and retrace of every line, one after another
    return est._replace(steps=est.steps * scans, seconds=est.seconds * scans)
