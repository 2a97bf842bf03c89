"""afmjax: a JAX differentiable simulator of tapping-mode and bimodal AFM.

Data flow: `Params` (SI) + `Surface` -> `make_run` (static settings) -> `simulate` -> `Result`
-> `observables`. See "The model" in the README for units and conventions.
"""

# xla_loops sets XLA options on import; no module here starts JAX's backend on import, which
# reads them once (tests/test_xla_loops.py).
from . import cache, controllers, devices, dynamics, estimators, interrupt, progress, provenance, units, xla_loops
from .engage import engage, engaging_run, start_height
from .errors import ParameterError, SimulationDiverged
from .forces import effective_modulus, interaction_force
from .loop import Control, LoopSpec, free_amplitude_nm, make_control, setpoint_nm
from .model import Model, build_model, free_response
from .observables import (
    check_finite,
    half_peak_to_peak,
    impact_list,
    mean_deflection,
    mode_lockin,
    record_tones,
    summary,
    tone_lockin,
)
from .params import Params, apply_overrides, modal_mass, params_to_dict, replace, validate_params
from .presets import PRESETS, Preset, get_preset, place_base, preset_names
from .qcontrol import q_controlled
from .simulation import Result, Run, Trace, make_run, simulate
from .surfaces import (
    Surface,
    flat,
    named_surface,
    profile,
    ramp,
    sinusoid,
    square,
    step,
    with_material,
)

__version__ = "0.1.0"

__all__ = [
    "cache",
    "controllers",
    "devices",
    "dynamics",
    "estimators",
    "interrupt",
    "progress",
    "provenance",
    "units",
    "xla_loops",
    "engage",
    "engaging_run",
    "start_height",
    "ParameterError",
    "SimulationDiverged",
    "effective_modulus",
    "interaction_force",
    "Control",
    "LoopSpec",
    "make_control",
    "setpoint_nm",
    "free_amplitude_nm",
    "q_controlled",
    "Model",
    "build_model",
    "free_response",
    "check_finite",
    "half_peak_to_peak",
    "impact_list",
    "mean_deflection",
    "mode_lockin",
    "record_tones",
    "summary",
    "tone_lockin",
    "Params",
    "apply_overrides",
    "modal_mass",
    "params_to_dict",
    "replace",
    "validate_params",
    "PRESETS",
    "Preset",
    "get_preset",
    "place_base",
    "preset_names",
    "Result",
    "Trace",
    "Run",
    "make_run",
    "simulate",
    "Surface",
    "flat",
    "named_surface",
    "profile",
    "ramp",
    "sinusoid",
    "square",
    "step",
    "with_material",
    "__version__",
]
