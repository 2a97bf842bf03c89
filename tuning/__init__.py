"""Automatic Z-feedback gain tuning for afmjax (imports afmjax; afmjax never imports it)."""

from .autotune import GRADIENTS, TuneResult, autotune, raced, value_and_gradient
from .calibration import CALIBRATION, calibration_surface, calibration_surfaces
from .cmaes import CMAResult, cma_tune
from .compare import DEFAULT_METHODS, LINE_METHODS, METHODS, Comparison, compare
from .family import Family, draw_surfaces
from .judge import Judged, evaluate
from .methods import REGISTRY, Context, MethodResult, register, search_defaults
from .objective import (
    INSTRUMENT,
    METRICS,
    SAMPLE_METRICS,
    combine,
    configure,
    configured,
    loop_metrics,
    loop_sums,
    objective,
    sums_metrics,
    surface_metrics,
    with_gains,
)
from .problem import (
    ENVELOPE,
    Prepared,
    Problem,
    envelope_problem,
    held_out_problem,
    make_problem,
    prepare,
    problem_dict,
    replicate,
    surface_labels,
)
from .screen import SCREEN_POINTS, screen_points
from .specimen import Specimen, sample_problem
from .stats import paired_ratio
from .sweep import REGIMES, log_grid, objectives, regimes, sweep
from .zn import Ultimate, decay_ratio, oscillation_period, ultimate_gain, zn_rules

__all__ = [
    "Family",
    "draw_surfaces",
    "SCREEN_POINTS",
    "screen_points",
    "search_defaults",
    "objectives",
    "sample_problem",
    "Specimen",
    "METHODS",
    "DEFAULT_METHODS",
    "LINE_METHODS",
    "Judged",
    "cma_tune",
    "CMAResult",
    "autotune",
    "raced",
    "TuneResult",
    "value_and_gradient",
    "GRADIENTS",
    "REGISTRY",
    "Context",
    "MethodResult",
    "register",
    "paired_ratio",
    "Comparison",
    "compare",
    "evaluate",
    "METRICS",
    "INSTRUMENT",
    "configure",
    "configured",
    "combine",
    "objective",
    "surface_metrics",
    "with_gains",
    "CALIBRATION",
    "Prepared",
    "Problem",
    "calibration_surface",
    "calibration_surfaces",
    "problem_dict",
    "surface_labels",
    "loop_metrics",
    "loop_sums",
    "sums_metrics",
    "SAMPLE_METRICS",
    "make_problem",
    "ENVELOPE",
    "envelope_problem",
    "held_out_problem",
    "prepare",
    "replicate",
    "REGIMES",
    "log_grid",
    "regimes",
    "sweep",
    "Ultimate",
    "decay_ratio",
    "oscillation_period",
    "ultimate_gain",
    "zn_rules",
]
