"""Probe-loss recovery: the gains a loop takes while the tip is off the sample, sized so that the
base comes down as fast as the specimen falls away under the tip.

While the tip is off a falling side, the amplitude heads for the free one and the loop's error
is capped at A_f - A_r whatever its gains, so the integral lowers the base at Ki e, e the error.
A side of slope s scanned at speed v falls away at v s: a loop whose Ki e stays below that
cannot follow it down, and the tip stays off until the side ends (on a measured image of 0.5 um
with 80 nm particles at 250 um/s: the default tune's loop, Ki 1.5e4 /s, off the sample 18 % of
the run, ZN-PI's, Ki 1.1e5 /s, 1.4 %). A gain that large at every step would make the loop ring
on the flat, so it acts only while the tip is lost: `with_recovery` makes the loop the hybrid
controller (`afmjax.loop`: lost above A_r + loss_ratio (A_f - A_r), found again below half that,
every switch bumpless), its second set the loop's own gains with Ki raised to `recovery_ki`.
While lost the error is at least the found threshold's, loss_ratio (A_f - A_r) / 2, so that
Ki = v s / (loss_ratio (A_f - A_r) / 2) lowers the base at v s or faster for as long as the
tip is lost. A loop that never loses the tip runs its own gains throughout.

`falling_slope` reads s from the specimen itself, along the lines an image scans: a quantile of
its slopes (the steepest few pixels of a measured image are often its noise).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .errors import ParameterError
from .loop import Control, LoopSpec, free_amplitude_nm, setpoint_nm
from .params import Params

__all__ = ["falling_slope", "recovery_ki", "with_recovery", "SLOPE_QUANTILE"]

SLOPE_QUANTILE = 0.99  # of the falling slopes: the steepest 1 % of a line is left to the loop's own gains


def falling_slope(sample, lines: int, *, quantile: float = SLOPE_QUANTILE, points: int = 2001) -> float:
    """The ``quantile`` of the falling slopes [-] (height lost per length scanned, trace and
    retrace both: a side that rises on the trace falls on the retrace) of ``sample`` (an
    `afmjax.imaging.Sample`) along the ``lines`` lines an image scans (y = (k + 1/2) size / lines),
    each sampled at ``points`` points."""
    if not (isinstance(lines, int | np.integer) and lines >= 1):
        raise ParameterError("lines", lines, "a whole number of scan lines >= 1")
    if not (0.0 < quantile <= 1.0):
        raise ParameterError("quantile", quantile, "a fraction in (0, 1]")
    from .imaging import line_positions

    x = np.linspace(0.0, sample.size, int(points))
    slopes = []
    for y_line in line_positions(sample, lines):
        y = np.full_like(x, y_line)
        h = np.asarray(sample.height(x, y), dtype=float)
        slopes.append(np.abs(np.diff(h)) / np.diff(x))
    s = float(np.quantile(np.concatenate(slopes), quantile))
    if not math.isfinite(s):
        raise ParameterError("sample", sample.name, "finite heights along its lines")
    return s


def recovery_ki(params: Params, control: Control, *, speed: float, slope: float) -> float:
    """The integral gain [1/s] that lowers the base at ``speed`` [m/s] x ``slope`` [-] or faster
    for as long as the tip is lost: v s / e_min, e_min = ``control.loss_ratio`` (A_f - A_r) / 2,
    the smallest error of the lost state (below it the probe counts as found again)."""
    if not (math.isfinite(speed) and speed > 0):
        raise ParameterError("speed", speed, "a scan speed > 0 m/s")
    if not (math.isfinite(slope) and slope >= 0):
        raise ParameterError("slope", slope, "a falling slope >= 0 (height per length)")
    gap = (free_amplitude_nm(params, control) - setpoint_nm(params, control)) * 1e-9
    return float(speed * slope / (0.5 * float(control.loss_ratio) * gap))


def with_recovery(control: Control, spec: LoopSpec, ki_lost: float) -> tuple[Control, LoopSpec]:
    """The loop (``control``, ``spec``) as the hybrid controller whose set while the tip is lost is
    its own gains with Ki raised to ``ki_lost`` [1/s] (kept where its own is higher)."""
    if spec.form == "hybrid":
        raise ParameterError("recovery", "on", "a loop that is not already the hybrid controller (it has a lost set)")
    if spec.adapt:
        raise ParameterError("recovery", "on", "a fixed loop (a self-retuning loop cannot be the hybrid controller)")
    if spec.form == "p":
        raise ParameterError("recovery", "on", "a loop with an integral (form pi, pid, pii or piid)")
    if not (math.isfinite(ki_lost) and ki_lost >= 0):
        raise ParameterError("ki_lost", ki_lost, "an integral gain >= 0 [1/s]")
    lost = dict(kp2=control.kp, ki2=max(float(control.ki), float(ki_lost)), kii2=control.kii, kd2=control.kd)
    return dataclasses.replace(control, **lost), dataclasses.replace(spec, form="hybrid")
