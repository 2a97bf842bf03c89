"""afmjax: a JAX differentiable simulator of tapping-mode and bimodal AFM.

Data flow: `Params` (SI) + `Surface` -> `make_run` (static settings) -> `simulate` -> `Result`
-> `observables`. The docs (``docs/model.md``) give the model, its units and conventions.
"""

# Importing afmjax sets nothing global: the XLA options are `configure_xla()`, the CPU devices
# `devices.use_host_cores()`, the compile cache `cache.use_compile_cache()`, each called by the
# console script (tests/test_xla_loops.py checks that no import starts JAX's backend).
from . import (
    adaptation,
    batching,
    cache,
    compiles,
    contact,
    controllers,
    devices,
    dynamics,
    estimators,
    feedforward,
    interrupt,
    loopfile,
    progress,
    provenance,
    recovery,
    specimen,
    units,
    xla_loops,
)
from .apd import APDCurve, apd_sweep, read_apd_csv
from .engage import engage, engaged_state, engaging_run, simulate_engaged, start_height
from .errors import ParameterError, SimulationDiverged
from .fit import FitResult, fit_apd
from .forces import effective_modulus, interaction_force
from .loop import Control, LoopSpec, free_amplitude_nm, make_control, setpoint_nm
from .loopfile import read_loop, write_loop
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
from .qcontrol import DRIVE_LIMIT, drive_scale, q_controlled, q_floor
from .raster import RasterResult, raster
from .reductions import LoopSums, Window
from .result import Result, Trace
from .run import Run, make_run
from .simulation import simulate
from .specimen import read_sample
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
from .xla_loops import configure_xla

__version__ = "0.1.0"

__all__ = [
    "batching",
    "cache",
    "compiles",
    "contact",
    "controllers",
    "devices",
    "dynamics",
    "estimators",
    "feedforward",
    "adaptation",
    "interrupt",
    "loopfile",
    "progress",
    "provenance",
    "recovery",
    "specimen",
    "read_sample",
    "units",
    "xla_loops",
    "configure_xla",
    "engage",
    "engaged_state",
    "simulate_engaged",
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
    "read_loop",
    "fit_apd",
    "FitResult",
    "APDCurve",
    "apd_sweep",
    "read_apd_csv",
    "apd",
    "write_loop",
    "q_floor",
    "drive_scale",
    "DRIVE_LIMIT",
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
    "Window",
    "LoopSums",
    "Run",
    "make_run",
    "raster",
    "RasterResult",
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
