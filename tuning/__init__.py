"""Automatic Z-feedback gain tuning for afmjax (imports afmjax; afmjax never imports it)."""

from .zn import Ultimate, decay_ratio, oscillation_period, ultimate_gain, zn_rules

__all__ = ["Ultimate", "decay_ratio", "oscillation_period", "ultimate_gain", "zn_rules"]
