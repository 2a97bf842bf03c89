"""``afmjax loop FILE``: a loop file's PI gains in the forms instrument controllers publish."""

from __future__ import annotations

import json

import numpy as np

from ..errors import ParameterError
from . import common
from .app import Command


def add_arguments(p):
    """The flags of ``afmjax loop``."""
    p.add_argument("file", help="a loop file (afmjax tune --out writes loop.toml and loops/*.toml)")
    p.add_argument(
        "--sensitivity-mv-per-nm",
        type=float,
        help="the detector's amplitude sensitivity [mV of amplitude signal per nm of oscillation]: the forms that "
        "read volts (Nanonis, RHK Linear) need it (default: stated as a missing factor)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    """Run ``afmjax loop`` on the parsed flags ``args``; returns the exit status."""
    from ..controller_forms import SELF_REFERENCING, controller_forms
    from ..loopfile import read_loop
    from ..presets import get_preset

    loop = read_loop(args.file, flag="file")
    form = loop.loop["form"]
    if form != "pi":
        raise ParameterError("file", args.file, f"a PI loop (this one is {form}: its other gains have no common form)")
    preset = get_preset(loop.preset or "tapping")
    free = float(np.asarray(loop.params.get("drive_amplitude", preset.params.drive_amplitude)).ravel()[0])
    setpoint = float(loop.loop.get("setpoint", 0.9))
    sens = common.positive("--sensitivity-mv-per-nm", args.sensitivity_mv_per_nm)
    rows = controller_forms(
        float(loop.loop["kp"]),
        float(loop.loop["ki"]),
        setpoint_m=setpoint * free,
        sensitivity_v_per_m=None if sens is None else sens * 1e-3 / 1e-9,
    )
    adapt = bool(loop.loop.get("adapt", False))
    tall = None
    if adapt:  # the self-retuning loop's tall set, in the same forms
        kw = dict(setpoint_m=setpoint * free, sensitivity_v_per_m=None if sens is None else sens * 1e-3 / 1e-9)
        tall = controller_forms(float(loop.loop["kp_tall"]), float(loop.loop["ki_tall"]), **kw)
    out = {
        "file": args.file,
        "setpoint_amplitude_m": setpoint * free,
        "sensitivity_v_per_m": None if sens is None else sens * 1e6,
        "forms": rows,
        "self_referencing": SELF_REFERENCING,
    }
    if adapt:
        out["tall_forms"] = tall
        out["schedule"] = {k: float(loop.loop[k]) for k in ("adapt_height", "adapt_width", "ff_gain", "ff_gain_tall")}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"afmjax loop {args.file}: PI at A_r = {setpoint:g} x {free * 1e9:.4g} nm = {setpoint * free * 1e9:.4g} nm")
    _print_forms(rows)
    if adapt:
        sched = out["schedule"]
        print(
            f"  self-retuning (afmjax.adaptation): the set above over low features, this one over tall ones, blended "
            f"line by line at a measured change between lines of {sched['adapt_height'] * 1e9:.3g} nm (width "
            f"{sched['adapt_width']:.3g} in log units; feedforward gain {sched['ff_gain']:.3g} -> "
            f"{sched['ff_gain_tall']:.3g}); a controller without gain scheduling runs one set:"
        )
        _print_forms(tall)
    for name, why in SELF_REFERENCING.items():
        print(f"  {name}: {why}")
    print("  the sign: the base retracts when the amplitude falls; set it by the controller's polarity, not a gain")
    return 0


def _print_forms(rows):
    for r in rows:
        value = "x 1/S (give --sensitivity-mv-per-nm)" if r["value"] is None else f"{r['value']:.4g} {r['unit']}"
        print(f"  {r['controller']:37} {r['parameter']:18} {value:26} [{r['source']}]")


COMMAND = Command("loop", "a loop file's gains in the forms that instrument controllers take", add_arguments, run)
