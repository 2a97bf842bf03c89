"""``afmjax dynamics approach|bifurcation|regimes``: the nonlinear dynamics of the tapping cantilever.

A thin layer over `afmjax.dynamics` (`approach_retract`, `bifurcation`, `regime_map`).
"""

from __future__ import annotations

import json

import numpy as np

from . import common
from .app import Command, Parser


def add_arguments(parser):
    """The flags of ``afmjax dynamics`` and its three subcommands."""
    dsub = parser.add_subparsers(dest="what", required=True, parser_class=Parser)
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
        common.add_instrument_flags(p)
        p.add_argument("--periods", type=float, default=periods, help=f"drive periods per point (default {periods})")
        p.add_argument("--window", type=float, default=window, help=f"observed periods at the end (default {window})")
        p.add_argument("--dt-ns", type=float, help="time step [ns] (default: the preset's)")
        p.add_argument("--mode", default="exact", help="exact (impact reset) or smooth (penalty contact)")
        p.add_argument("--impact", default=None, help="reset or none (default: the preset's)")
        p.add_argument("--x64", action="store_true", help="integrate in float64")
        common.add_output_flags(p)
        common.long_flags(p)
        if p is not app:
            common.add_loop_flags(p.add_argument_group("feedback loop (for Control-field parameters such as kp, ki)"))


def _points_bar(total, args):
    """A bar over the points of a dynamics command and the tick the library calls per point."""
    from ..progress import bar

    progress = bar(total, desc=f"dynamics {args.what}", unit="point", quiet=args.quiet)

    def tick(i, st):
        progress.set_postfix_str(st.regime, refresh=False)
        progress.update(i + 1 - progress.n)

    return progress, tick


def run(args) -> int:
    """Run ``afmjax dynamics`` on the parsed flags ``args``; returns the exit status."""
    import time

    from .. import dynamics as dyn
    from ..estimate import estimate
    from ..run import make_run

    preset, mode, impact, params, dt = common.run_setup(args)
    common.noiseless(params, "dynamics")
    periods = common.positive("--periods", args.periods)
    window = common.positive("--window", args.window)
    opts = dict(dt=dt, periods=periods, window=window, mode=mode, impact=impact, x64=args.x64)
    head = {"preset": preset.name, "mode": mode, "impact": impact, "dt_s": dt, "periods": periods, "window": window}
    control, spec = (None, None) if args.what == "approach" else common.loop_from_flags(args, preset)
    if args.what == "approach":
        n = 2 * (int(abs(args.to_nm - args.from_nm) / args.step_nm) + 1) if args.step_nm and args.step_nm > 0 else 0
    elif args.what == "bifurcation":
        vals = common.values("--values", args.values)
        n = len(vals)
    else:
        xs, ys = common.values("--x-values", args.x_values), common.values("--y-values", args.y_values)
        n = len(xs) * len(ys)
    if args.dry_run:
        one = estimate(
            make_run(params, dt=dt, periods=periods, window=window, mode=mode, impact=impact, x64=args.x64, loop=spec),
            params.n_modes,
            params.n_tones,
        )
        return common.dry_run(args, one._replace(trajectories=max(n, 1), seconds=one.seconds * max(n, 1)))
    progress, tick = _points_bar(n, args)
    t0 = time.perf_counter()
    if args.what == "approach":
        out = dyn.approach_retract(
            params, from_nm=args.from_nm, to_nm=args.to_nm, step_nm=args.step_nm, progress=tick, **opts
        )
        title = f"{preset.name}, {mode} mode: approach and retract"
        plot = lambda: plotting.plot_approach(out, args.plot, title=title)  # noqa: E731
    elif args.what == "bifurcation":
        out = dyn.bifurcation(
            params,
            args.parameter,
            vals,
            continued=not args.no_continuation,
            control=control,
            loop=spec,
            progress=tick,
            **opts,
        )
        title = f"{preset.name}, {mode} mode: bifurcation diagram"
        plot = lambda: plotting.plot_bifurcation(out, args.plot, title=title)  # noqa: E731
    else:
        out = dyn.regime_map(params, (args.x, xs), (args.y, ys), control=control, loop=spec, progress=tick, **opts)
        title = f"{preset.name}, {mode} mode: regimes"
        plot = lambda: plotting.plot_regime_map(out, args.plot, title=title)  # noqa: E731
    progress.close()
    out = head | out | {"wall_s": time.perf_counter() - t0}
    out["provenance"] = common.provenance_of(args, params, **head, loop=common.loop_record(control, spec))
    if args.plot:
        from .. import plotting

        plot()
        common.stamp(args.plot, out["provenance"])
    if args.json:
        print(json.dumps(out))
    else:
        _print_dynamics(args.what, out)
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def _print_dynamics(what, out):
    print(f"afmjax dynamics {what}: preset {out['preset']}, {out['mode']} mode, {out['wall_s']:.1f} s")
    if what == "approach":
        print("  branch    b [nm]   A [nm]  phase [deg]  min l [nm]  F_peak [nN]  E_dis [aJ]  regime")
        for branch in ("approach", "retract"):
            for r in out[branch]:
                print(
                    f"  {branch:8s} {r['base_nm']:7.2f} {r['amplitude_nm']:8.3f} {r['phase_deg']:11.2f} "
                    f"{r['min_distance_nm']:11.3f} {r['peak_force_nN']:12.3f} "
                    f"{r['dissipated_energy_aJ_per_period']:11.4f}  {r['regime']}"
                )
    elif what == "bifurcation":
        print(f"  {out['parameter']:>14s}  regime      distinct strobe values")
        for v, reg, s in zip(out["values"], out["regimes"], out["strobe_nm"], strict=True):
            print(f"  {v:14.6g}  {reg:10s}  {len(np.unique(np.round(s, 3)))}")
    else:
        print(
            f"  rows: {out['y']} (top to bottom), columns: {out['x']} = {out['x_values'][0]:.4g} .. "
            f"{out['x_values'][-1]:.4g}"
        )
        short = {"free": "free", "chaotic": "chaos", "aperiodic": "aper", "probe-loss": "lost", "diverged": "div"}
        for v, row, per in zip(out["y_values"], out["regimes"], out["periods"], strict=True):
            print(f"  {v:12.6g}  " + " ".join(f"{short.get(r, f'P{n}'):>5s}" for r, n in zip(row, per, strict=True)))


COMMAND = Command(
    "dynamics", "nonlinear dynamics: approach-retract curves, bifurcations, regime maps", add_arguments, run
)
