"""``afmjax presets``: the parameter sets, shown in the units users read (nm, kHz, N/m, GPa) or as SI JSON."""

from __future__ import annotations

import json
import math

from ..presets import PRESETS
from .app import Command


def add_arguments(p):
    """The flags of ``afmjax presets``."""
    p.add_argument("--json", action="store_true", help="every field of every preset, SI, as JSON")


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


def run(args) -> int:
    """Run ``afmjax presets``: print every preset; returns the exit status."""
    from ..params import params_to_dict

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
        print(
            f"  run: dt {p.dt * 1e9:g} ns, {p.periods:g} periods, surface {p.surface}, impact {p.impact}, "
            f"loop estimator {p.estimator}"
        )
        print(f"  base height: {p.base_height * 1e9:.4g} nm above the surface under the tip (--base-nm)")
        fields = params_to_dict(p.params)
        for field, value in fields.items():
            if field in _SHOWN:
                label, unit, scale = _SHOWN[field]
                print(f"  {label:28s} {_shown(value, scale)} {unit}".rstrip())
        print(f"  {'force model':28s} {fields['force_model']}")
    return 0


COMMAND = Command("presets", "list the presets and their parameters", add_arguments, run)
