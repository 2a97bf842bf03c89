"""Automatic Z-feedback gain tuning for afmjax (imports afmjax; afmjax never imports it)."""

from .compare import METHODS, Comparison, compare, evaluate
from .objective import METRICS, combine, objective, surface_metrics, with_gains
from .problem import CALIBRATION, Prepared, Problem, calibration_surface, loop_metrics, make_problem, prepare, replicate
from .sweep import REGIMES, log_grid, regimes, sweep
from .zn import Ultimate, decay_ratio, oscillation_period, ultimate_gain, zn_rules

__all__ = [
    "METHODS",
    "Comparison",
    "compare",
    "evaluate",
    "METRICS",
    "combine",
    "objective",
    "surface_metrics",
    "with_gains",
    "CALIBRATION",
    "Prepared",
    "Problem",
    "calibration_surface",
    "loop_metrics",
    "make_problem",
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
