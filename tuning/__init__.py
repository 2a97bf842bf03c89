"""Automatic Z-feedback gain tuning for afmjax (imports afmjax; afmjax never imports it)."""

from .cmaes import cma_tune
from .compare import DEFAULT_METHODS, METHODS, Comparison, Judged, compare, evaluate
from .objective import INSTRUMENT, METRICS, combine, configure, objective, surface_metrics, with_gains
from .problem import CALIBRATION, Prepared, Problem, calibration_surface, loop_metrics, make_problem, prepare, replicate
from .stats import paired_ratio
from .sweep import REGIMES, log_grid, regimes, sweep
from .zn import Ultimate, decay_ratio, oscillation_period, ultimate_gain, zn_rules

__all__ = [
    "METHODS",
    "DEFAULT_METHODS",
    "Judged",
    "cma_tune",
    "paired_ratio",
    "Comparison",
    "compare",
    "evaluate",
    "METRICS",
    "INSTRUMENT",
    "configure",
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
