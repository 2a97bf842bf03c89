"""The ``afmjax`` command with the tuning commands: ``afmjax tune`` and ``afmjax sweep``.

Every other command goes to `afmjax.cli` (the simulator's own command line, which knows nothing
of tuning). Bad input: one line naming the parameter, exit 2; results already computed (sweep
chunks, the tune's per-method results printed so far) are kept.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import afmjax as aj
from afmjax import cli as sim_cli

from .compare import DEFAULT_METHODS, METHODS

__all__ = ["main", "METHODS"]

TUNABLE_FORMS = ("pi", "pid", "pii", "piid")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"afmjax: error: {message}\n")


def _problem_flags(p):
    p.add_argument("--preset", default="tapping", help="parameter set (default tapping)")
    p.add_argument("--surfaces", default="flat,ramp,square", help="calibration surfaces: flat, ramp, square, step")
    p.add_argument("--controller", default="pi", help="pi (default), pid, pii or piid")
    p.add_argument("--estimator", default="lockin", help="ideal, peak or lockin (default)")
    p.add_argument("--periods", type=float, default=600.0, help="tracking run length [drive periods] (default 600)")
    p.add_argument("--dt-ns", type=float, default=8.0, help="time step [ns] (default 8)")
    p.add_argument("--robust", default="mean", help="mean or worst over the surfaces (default mean)")
    p.add_argument("--replica-noise", default="offset",
                   help="what makes replicas differ: offset (the engaged deflection moved 1e-3 nm per replica, "
                   "default) or thermal (the thermal force, a stream per replica)")  # fmt: skip
    p.add_argument("--temperature", type=float, default=300.0, help="[K] of thermal replicas (default 300)")
    p.add_argument("--q-effective", type=float, default=None,
                   help="Q-control at this effective Q_1 for every method, the drive raised so that A_f and A_r "
                   "stay (default: off; method grad-q tunes it)")  # fmt: skip
    p.add_argument("--own-estimate", action="store_true",
                   help="take the error (ISE) from each loop's own amplitude estimate, not from the fixed 20 kHz "
                   "reference lock-in (the default: a loop cannot lower its measured error by smoothing its "
                   "estimate)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bars (stderr)")


def build_parser():
    parser = _Parser(prog="afmjax tune|sweep", description="Z-feedback gain tuning")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    tune = sub.add_parser("tune", help="tune the gains with every method and compare them in exact mode")
    _problem_flags(tune)
    tune.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                      help=f"comma separated: {', '.join(METHODS)} (default all but cma, cma-4x)")  # fmt: skip
    tune.add_argument("--grid", type=int, default=12, help="grid points per axis for 'grid' (default 12)")
    tune.add_argument("--kp-range", default="0.1,30", help="Kp range of the grid MIN,MAX (default 0.1,30)")
    tune.add_argument("--ki-range", default="1e3,1e6", help="Ki range of the grid MIN,MAX [1/s] (default 1e3,1e6)")
    tune.add_argument("--steps", type=int, default=24, help="gradient iterations at most (default 24)")
    tune.add_argument("--learning-rate", type=float, default=1.0, help="Adam step on log gains (default 1.0)")
    tune.add_argument(
        "--starts",
        type=int,
        default=2,
        help="gradient tuner chains racing a third of --steps; the best goes on (default 2)",
    )
    tune.add_argument(
        "--start",
        default="kp=1,ki=1e4,lockin_bandwidth=2e4",
        help="gradient start: KP,KI or NAME=VALUE,... over any loop setting, e.g. kp=1,ki=1e4,kd=1e-7 "
        "(default kp=1,ki=1e4,lockin_bandwidth=2e4; grad-q adds q_effective=50)",
    )
    tune.add_argument(
        "--truncate-periods",
        type=float,
        default=20.0,
        help="backpropagate through segments of this many periods (default 20; 0: the whole run)",
    )
    tune.add_argument(
        "--replicas",
        type=int,
        default=32,
        help="runs per surface, each slightly perturbed, for the judged (exact) objectives: mean, "
        "standard error and paired intervals (default 32; a single run's ISE scatters by 20-50 %%)",
    )
    tune.add_argument(
        "--gradient",
        default="smoothing",
        help="the gradient tuners' derivative: smoothing (default: antithetic Gaussian smoothing of the exact "
        "objective, 4 directions of 0.1 in log units), reverse or forward (AD through the smooth surrogate, "
        "truncated; forward: a jvp per setting)",
    )
    tune.add_argument(
        "--select-replicas",
        type=int,
        default=8,
        help="runs per surface that the grid-free tuners (grad, grad-q, cma) select on, disjoint from the judging "
        "ones (default 8)",
    )
    tune.add_argument("--out", help="folder for the plots and results.json; finished methods are kept there and a "
                      "rerun of the same command resumes")  # fmt: skip
    tune.add_argument("--json", action="store_true", help="print one JSON object")
    tune.add_argument("--dry-run", action="store_true", help="print what one evaluation and the grid cost; run nothing")
    sw = sub.add_parser("sweep", help="run (or resume) a Kp x Ki sweep into a folder")
    _problem_flags(sw)
    sw.add_argument("--grid", type=int, default=12, help="points per axis (default 12, as tune's grid; ~1 min)")
    sw.add_argument("--kp-range", default="0.1,30", help="MIN,MAX (default 0.1,30)")
    sw.add_argument("--ki-range", default="1e3,1e6", help="MIN,MAX [1/s] (default 1e3,1e6)")
    sw.add_argument("--chunk", type=int, default=64, help="points per chunk (default 64)")
    sw.add_argument("--replicas", type=int, default=1, help="perturbed runs per surface, averaged (default 1)")
    sw.add_argument("--out", required=True, help="folder: meta.json and one file per finished chunk")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="run the chunks on a Dask cluster (tcp://HOST:8786); its "
                    "workers write the chunk files, so --out must be a folder they share")  # fmt: skip
    sw.add_argument("--plot", help="heat maps of the objective and the regimes (PNG)")
    sw.add_argument("--json", action="store_true", help="print one JSON object")
    sw.add_argument("--dry-run", action="store_true", help="print the sweep's steps, memory and time; run nothing")
    return parser


def _range(flag, text):
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise aj.ParameterError(flag, text, "MIN,MAX") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise aj.ParameterError(flag, text, "0 < MIN < MAX")
    return lo, hi


def _start(text):
    """--start: 'KP,KI' or 'NAME=VALUE,...' over any numeric loop setting (kp, ki, kii, kd,
    lockin_bandwidth, setpoint, ...), each tuned in log space from that positive value."""
    import dataclasses

    from afmjax.loop import Control

    from .objective import INSTRUMENT

    fields = {f.name for f in dataclasses.fields(Control)} | set(INSTRUMENT)
    if "=" not in text:
        kp, ki = _range("--start", text) if text.count(",") == 1 else (None, None)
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


def _problem(args):
    from .problem import make_problem

    surfaces = tuple(s for s in args.surfaces.split(",") if s)
    if args.controller not in TUNABLE_FORMS:
        raise aj.ParameterError("--controller", args.controller, f"one of {', '.join(TUNABLE_FORMS)}")
    if args.robust not in ("mean", "worst"):
        raise aj.ParameterError("--robust", args.robust, "mean or worst")
    for flag, value in (("--periods", args.periods), ("--dt-ns", args.dt_ns)):
        if not (np.isfinite(value) and value > 0):
            raise aj.ParameterError(flag, value, "a finite value > 0")
    from .problem import REPLICA_NOISE

    if args.replica_noise not in REPLICA_NOISE:
        raise aj.ParameterError("--replica-noise", args.replica_noise, f"one of {', '.join(REPLICA_NOISE)}")
    if not (np.isfinite(args.temperature) and args.temperature > 0):
        raise aj.ParameterError("--temperature", args.temperature, "a temperature > 0 K")
    if args.q_effective is not None and not (np.isfinite(args.q_effective) and args.q_effective > 0):
        raise aj.ParameterError("--q-effective", args.q_effective, "an effective quality factor > 0")
    return make_problem(preset=args.preset, surfaces=surfaces, form=args.controller, estimator=args.estimator,
                        periods=args.periods, dt=args.dt_ns * 1e-9, q_effective=args.q_effective,
                        reference=not args.own_estimate)  # fmt: skip


def _tune(args) -> int:
    from .compare import compare

    methods = [m for m in args.methods.split(",") if m]
    for m in methods:
        if m not in METHODS:
            raise aj.ParameterError("--methods", m, f"from {', '.join(METHODS)}")
    problem = _problem(args)
    kp_range, ki_range = _range("--kp-range", args.kp_range), _range("--ki-range", args.ki_range)
    start = _start(args.start)
    from afmjax.controllers import FORMS, Gains

    for name in start:
        if name in Gains._fields and name not in FORMS[problem.form]:
            raise aj.ParameterError("--start", name, f"a gain of the {problem.form.upper()} controller "
                                    f"({', '.join(FORMS[problem.form])})")  # fmt: skip
    if not (isinstance(args.grid, int) and 2 <= args.grid <= 256):
        raise aj.ParameterError("--grid", args.grid, "2 to 256 points per axis")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
    if not (isinstance(args.replicas, int) and 1 <= args.replicas <= 64):
        raise aj.ParameterError("--replicas", args.replicas, "1 to 64")
    if not (isinstance(args.select_replicas, int) and 1 <= args.select_replicas <= 64):
        raise aj.ParameterError("--select-replicas", args.select_replicas, "1 to 64")
    from .autotune import GRADIENTS

    if args.gradient not in GRADIENTS:
        raise aj.ParameterError("--gradient", args.gradient, f"one of {', '.join(GRADIENTS)}")
    if {"grad", "grad-q"} & set(methods) and not (isinstance(args.steps, int) and args.steps >= 1):
        raise aj.ParameterError("--steps", args.steps, "at least 1 gradient iteration (or leave grad out of --methods)")
    if not (np.isfinite(args.learning_rate) and args.learning_rate > 0):
        raise aj.ParameterError("--learning-rate", args.learning_rate, "a finite step > 0")
    if not (isinstance(args.starts, int) and 1 <= args.starts <= 16):
        raise aj.ParameterError("--starts", args.starts, "1 to 16 gradient tuner chains")
    if args.dry_run:
        return _tune_dry_run(args, problem, methods)
    t0 = time.perf_counter()
    comp = compare(problem, methods=methods, replicas=args.replicas, robust=args.robust, grid=args.grid,
                   kp_range=kp_range, ki_range=ki_range, grid_out=os.path.join(args.out, "grid") if args.out else None,
                   start=start, steps=args.steps, learning_rate=args.learning_rate, starts=args.starts,
                   truncate=args.truncate_periods or None, traces=bool(args.out), progress=not args.quiet,
                   on_result=None if args.json else (lambda e: _print_row(e, problem.surfaces)),
                   out=args.out, replica_noise=args.replica_noise, temperature=args.temperature,
                   gradient=args.gradient, select_replicas=args.select_replicas)  # fmt: skip
    out = {"problem": _problem_dict(problem, args), "results": comp.results, "wall_s": time.perf_counter() - t0,
           "provenance": aj.provenance.provenance(argv=args.argv, params=comp.judge.params)}  # fmt: skip
    if args.out:
        text = json.dumps(out, indent=2, default=float)
        aj.interrupt.write_atomic(os.path.join(args.out, "results.json"), text.encode())
        from .plots import plot_tuning

        plot_tuning(out, comp.extra, comp.judge, args.out)
        for name in os.listdir(args.out):
            if name.endswith(".png"):
                aj.provenance.stamp_png(os.path.join(args.out, name), out["provenance"])
    if args.json:
        print(json.dumps(out, default=float))
    elif args.out:
        print(f"written: {args.out}/results.json and plots")
    return 0


def _problem_dict(problem, args):
    import dataclasses

    noise = {"replica_noise": args.replica_noise}
    if args.replica_noise == "thermal":
        noise["temperature_k"] = args.temperature
    return dataclasses.asdict(problem) | {"robust": args.robust} | noise


def _print_row(entry, surfaces):
    if not hasattr(_print_row, "header"):
        columns = " ".join(f"{s + ' ISE':>11} {'x ZN':>5}" for s in surfaces)
        print(f"{'method':10} {'Kp':>8} {'Ki [1/s]':>9} {'f_c kHz':>7} {'Q_eff':>5} {'objective +- se':>20} "
              f"{'x ZN [95 % CI]':>24} {columns} {'Gsteps':>6} {'wall s':>6}")  # fmt: skip
        _print_row.header = True
    g = entry["gains"]
    # 3 significant digits: a ratio of 0.0188 is not 0.02
    per = " ".join(f"{entry['surfaces'][s]['ise_nm2_s']:11.4g} {entry['surfaces'][s].get('ratio_to_zn', np.nan):5.3g}"
                   for s in surfaces)  # fmt: skip
    obj = f"{entry['objective']:9.4g} +- {entry['objective_se']:<7.2g}"
    ci = entry.get("ratio_to_zn_ci95", (np.nan, np.nan))
    ratio = f"{entry.get('ratio_to_zn', np.nan):5.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"
    bw = g.get("lockin_bandwidth", np.nan) / 1e3
    q = g.get("q_effective", np.nan)
    print(f"{entry['method']:10} {g.get('kp', 0):8.4g} {g.get('ki', 0):9.4g} {bw:7.3g} {q:5.3g} {obj} {ratio:>24} "
          f"{per} {entry['trajectory_steps'] / 1e9:6.3g} {entry['wall_s']:6.1f}", flush=True)  # fmt: skip


def _sweep(args) -> int:
    from .objective import combine
    from .problem import prepare, replicate
    from .sweep import REGIMES, log_grid, regimes, sweep

    problem = _problem(args)
    kp, ki = _range("--kp-range", args.kp_range), _range("--ki-range", args.ki_range)
    if not (isinstance(args.grid, int) and 1 <= args.grid <= 256):
        raise aj.ParameterError("--grid", args.grid, "1 to 256 points per axis")
    if not (isinstance(args.replicas, int) and 1 <= args.replicas <= 64):
        raise aj.ParameterError("--replicas", args.replicas, "1 to 64")
    if not (isinstance(args.chunk, int) and args.chunk >= 1):
        raise aj.ParameterError("--chunk", args.chunk, "at least 1 point per chunk")
    if args.dry_run:
        return _sweep_dry_run(args, problem)
    client = _client(args.scheduler) if args.scheduler else None  # before the slow part: a bad address fails fast
    prep = replicate(prepare(problem), args.replicas, noise=args.replica_noise, temperature=args.temperature)
    names, values = log_grid(kp=(*kp, args.grid), ki=(*ki, args.grid))
    try:
        metrics, stats = sweep(prep, names, values, chunk=args.chunk, out=args.out, progress=not args.quiet,
                               client=client)  # fmt: skip
    finally:
        if client is not None:
            client.close()
    setpoint = float(aj.setpoint_nm(prep.params, problem.setpoint))
    objective = np.array([float(combine(m, robust=args.robust)) for m in metrics])
    labels = regimes(metrics, setpoint)
    best = int(np.nanargmin(np.where(np.isfinite(objective), objective, np.nan)))
    out = {
        "problem": _problem_dict(problem, args),
        "names": list(names),
        "best": {"gains": dict(zip(names, values[best].tolist(), strict=True)), "objective": objective[best]},
        "chunks": stats,
        "regimes": {r: int(np.sum(labels == i)) for i, r in enumerate(REGIMES)},
        "provenance": aj.provenance.provenance(argv=args.argv, params=prep.params),
    }
    if args.plot:
        from .plots import plot_sweep

        plot_sweep(values, objective, labels, args.grid, args.plot)
        aj.provenance.stamp_png(args.plot, out["provenance"])
    if args.json:
        print(json.dumps(out, default=float))
    else:
        print(f"sweep: {values.shape[0]} points, {stats['computed']} chunks computed, {stats['loaded']} loaded")
        print(
            f"  best Kp = {values[best, 0]:.4g}, Ki = {values[best, 1]:.4g} /s: objective {objective[best]:.4g} nm^2 s"
        )
        print("  regimes: " + ", ".join(f"{k} {v}" for k, v in out["regimes"].items()))
    return 0


def entry() -> None:
    """The ``afmjax`` console script: after an interruption the process ends at once (JAX's
    threads may still be running a computation that interpreter shutdown would wait on). JAX's
    CPU backend gets one device per core, which the tuner's batches are split over, and compiled
    programs are kept for the next run (`afmjax.cache`)."""
    aj.devices.use_host_cores()
    aj.cache.use_compile_cache()
    code = main()
    if code == aj.interrupt.EXIT_INTERRUPTED:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def _tracking_estimate(problem, trajectories):
    from afmjax.estimate import estimate
    from afmjax.loop import make_control

    from .problem import tracking_run

    params = aj.get_preset(problem.preset).params
    _, spec = make_control(problem.form, estimator=problem.estimator)
    return estimate(tracking_run(problem, params, spec), params.n_modes, params.n_tones, trajectories=trajectories)


def _tune_dry_run(args, problem, methods):
    judge = _tracking_estimate(problem, len(problem.surfaces) * args.replicas)
    parts = {"judged_evaluation": judge.as_dict()}
    if "grid" in methods:
        grid = _tracking_estimate(problem, 64 * len(problem.surfaces))  # the grid's chunks of 64 points
        parts["grid"] = grid._replace(trajectories=args.grid**2 * len(problem.surfaces),
                                      seconds=grid.seconds * -(-(args.grid**2) // 64)).as_dict()  # fmt: skip
    if args.json:
        print(json.dumps({"dry_run": parts, "methods": methods}))
        return 0
    print(f"afmjax tune (dry run): {len(methods)} methods, each judged on {judge.describe()}")
    if "grid" in parts:
        g = parts["grid"]
        print(f"  grid: {args.grid}^2 points, {g['trajectories']} trajectories, ~{g['seconds']:.3g} s")
    if {"grad", "grad-q"} & set(methods):
        if args.gradient == "smoothing":
            from .autotune import race_length, raced_iterations

            race, total = race_length(args.steps, args.starts), raced_iterations(args.steps, args.starts)
            print(f"  gradient tuners: up to {total} iterations ({args.starts} chains race {race}, the best goes on "
                  f"to {args.steps}), each 9 exact evaluations on {args.select_replicas} replicas per surface "
                  "(one vmapped call)")  # fmt: skip
        else:
            print(f"  gradient tuners: up to {args.steps} iterations, each a value and gradient (measured 5-10x a "
                  "forward evaluation) and, every third, an exact evaluation")  # fmt: skip
    return 0


def _sweep_dry_run(args, problem):
    per_point = len(problem.surfaces) * args.replicas
    points = args.grid**2
    chunk = _tracking_estimate(problem, min(args.chunk, points) * per_point)  # one chunk: its points only
    est = chunk._replace(trajectories=points * per_point, seconds=chunk.seconds * -(-points // args.chunk))
    if args.json:
        print(json.dumps({"dry_run": est.as_dict() | {"memory_bytes_per_chunk": chunk.memory_bytes}}))
    else:
        print(f"afmjax sweep (dry run): {est.describe()}; memory per chunk of {args.chunk} points")
    return 0


def _client(address):
    try:
        from distributed import Client
    except ImportError:
        raise aj.ParameterError("--scheduler", address, 'the Dask extra: pip install -e ".[distributed]"') from None
    try:
        return Client(address, timeout=10)
    except (OSError, TimeoutError) as exc:
        raise aj.ParameterError("--scheduler", address, f"the address of a running dask scheduler ({exc})") from None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv == ["--version"]:
        print(f"afmjax {aj.__version__}")
        return 0
    if argv in ([], ["-h"], ["--help"]):
        sim_cli.build_parser().print_help()
        print("\ntuning commands:\n  tune    tune the Z-loop gains with every method (afmjax tune --help)"
              "\n  sweep   run or resume a Kp x Ki sweep (afmjax sweep --help)")  # fmt: skip
        return 0 if argv else 2
    if argv[0] not in ("tune", "sweep"):
        return sim_cli.main(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv  # for the provenance records
    with aj.interrupt.watch():
        return _dispatch(args)


def _dispatch(args) -> int:
    try:
        return _tune(args) if args.command == "tune" else _sweep(args)
    except aj.ParameterError as exc:
        print(f"afmjax: error: {exc}", file=sys.stderr)
        return 2
    except aj.SimulationDiverged as exc:
        print(f"afmjax: {exc}", file=sys.stderr)
        return 3
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        return aj.interrupt.report()


if __name__ == "__main__":
    entry()
