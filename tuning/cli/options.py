"""What ``afmjax tune`` and ``afmjax sweep`` share: the tuning problem's flags and their checks."""

from __future__ import annotations

import dataclasses

import numpy as np

import afmjax as aj

__all__ = [
    "TUNABLE_FORMS",
    "add_problem_flags",
    "parse_range",
    "parse_start",
    "problem_from_flags",
    "problem_record",
    "tracking_estimate",
]

TUNABLE_FORMS = ("pi", "pid", "pii", "piid")


def add_problem_flags(p):
    """The flags that define the tuning problem (`tuning.make_problem`)."""
    p.add_argument("--preset", default="tapping", help="parameter set (default tapping)")
    p.add_argument("--surfaces", default="flat,ramp,square", help="calibration surfaces: flat, ramp, square, step")
    p.add_argument("--controller", default="pi", help="pi (default), pid, pii or piid")
    p.add_argument("--estimator", default="lockin", help="ideal, peak or lockin (default)")
    p.add_argument("--periods", type=float, default=600.0, help="tracking run length [drive periods] (default 600)")
    p.add_argument("--dt-ns", type=float, default=8.0, help="time step [ns] (default 8)")
    p.add_argument("--robust", default="mean", help="mean or worst over the surfaces (default mean)")
    p.add_argument(
        "--replica-noise",
        default="offset",
        help="what makes replicas differ: offset (the engaged deflection moved 1e-3 nm per replica, "
        "default) or thermal (the thermal force, a stream per replica)",
    )
    p.add_argument("--temperature", type=float, default=300.0, help="[K] of thermal replicas (default 300)")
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

    surfaces = tuple(s for s in args.surfaces.split(",") if s)
    if args.controller not in TUNABLE_FORMS:
        raise aj.ParameterError("--controller", args.controller, f"one of {', '.join(TUNABLE_FORMS)}")
    if args.robust not in ("mean", "worst"):
        raise aj.ParameterError("--robust", args.robust, "mean or worst")
    for flag, value in (("--periods", args.periods), ("--dt-ns", args.dt_ns)):
        if not (np.isfinite(value) and value > 0):
            raise aj.ParameterError(flag, value, "a finite value > 0")
    from ..problem import REPLICA_NOISE

    if args.replica_noise not in REPLICA_NOISE:
        raise aj.ParameterError("--replica-noise", args.replica_noise, f"one of {', '.join(REPLICA_NOISE)}")
    if not (np.isfinite(args.temperature) and args.temperature > 0):
        raise aj.ParameterError("--temperature", args.temperature, "a temperature > 0 K")
    if args.q_effective is not None and not (np.isfinite(args.q_effective) and args.q_effective > 0):
        raise aj.ParameterError("--q-effective", args.q_effective, "an effective quality factor > 0")
    return make_problem(
        preset=args.preset,
        surfaces=surfaces,
        form=args.controller,
        estimator=args.estimator,
        periods=args.periods,
        dt=args.dt_ns * 1e-9,
        q_effective=args.q_effective,
        reference=not args.own_estimate,
    )


def problem_record(problem, args):
    """The problem as the JSON outputs record it."""
    noise = {"replica_noise": args.replica_noise}
    if args.replica_noise == "thermal":
        noise["temperature_k"] = args.temperature
    return dataclasses.asdict(problem) | {"robust": args.robust} | noise


def tracking_estimate(problem, trajectories):
    """`afmjax.estimate.estimate` of one batch of ``trajectories`` tracking runs of ``problem``."""
    from afmjax.estimate import estimate
    from afmjax.loop import make_control

    from ..problem import tracking_run

    params = aj.get_preset(problem.preset).params
    _, spec = make_control(problem.form, estimator=problem.estimator)
    return estimate(tracking_run(problem, params, spec), params.n_modes, params.n_tones, trajectories=trajectories)
