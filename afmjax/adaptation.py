"""Gains that retune themselves from line to line: a schedule over how much the specimen changed.

A loop with ``LoopSpec.adapt`` runs every scan of a raster (`afmjax.raster`) with gains set
from the scans before it. From each scan's records of the base b and the amplitude error
e = A_r - A (both measured by the instrument; never the true surface) it takes the height
estimate h = b + e (the one `afmjax.feedforward` learns from) and compares it with the one the
previous scan in the same direction recorded (trace with trace, retrace with retrace): the RMS
s [m] of the difference about its least-squares line is how much the specimen changed from one
line to the next. Then

    theta = sigmoid(ln(s / adapt_height) / adapt_width)                  in (0, 1)
    Kp = Kp_flat^(1 - theta) Kp_tall^theta,   Ki likewise,
    L  = L_flat + theta (L_tall - L_flat)                                (feedforward gain)

`afmjax.Control`'s ``kp``, ``ki``, ``ff_gain`` are the flat set (for lines that repeat),
``kp_tall``, ``ki_tall``, ``ff_gain_tall`` the tall set (for lines that change),
``adapt_height`` [m] the change half way between them and ``adapt_width`` the schedule's width
in natural-log units of s.

Why the change between lines: the line-to-line feedforward rests on neighbouring lines being
alike. Where they are (a flat, terraces, a grating along the slow axis), the profile learned
from the line before does most of the work and the feedback can be gentle; where they are not
(particles, whose every line crosses them at another chord), the last line's profile
mispredicts and the feedback must carry the line. The change is the specimen's, seen through
the loop: what the loop does alike on both lines (its lag at an edge, a ringing locked to the
features) cancels in the difference, so the schedule reads little of its own gains (a schedule
on the height scale of one line measured the loop's own ringing on flat lines and fed it back:
measured, its weight climbed over the flat third of the mixed sample). The first scan in each
direction has nothing to compare with and runs with the flat set (theta 0).

Bounds: every scheduled gain lies between its two set values (a geometric or linear blend), so a
loop is as bounded as its two sets. Bumpless: at a change of Kp, the change of the P term at the
scan's last error moves into the controller's integral, so the command does not jump (as the
hybrid's switch, `afmjax.controllers`). With ``adapt_height`` 0 the schedule is off: theta = 0
and every gain is the flat set's, and the loop runs bit for bit as the fixed one with those
gains as arrays (as the tuners pass them; gains given as Python numbers a fixed loop converts
in double precision).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = [
    "ADAPTED",
    "height_estimate",
    "detrended_rms",
    "line_change",
    "schedule_weight",
    "scheduled",
    "scheduled_gains",
    "bumpless_shift",
]

ADAPTED = ("kp", "ki", "ff_gain")  # the Control fields the schedule sets, in `scheduled_gains`' order


def height_estimate(base, estimate, setpoint):
    """The height estimate b + (A_r - A) of records of the base ``base``, the loop's amplitude
    ``estimate`` and the set-point ``setpoint`` (one length unit)."""
    return base + (setpoint - estimate)


def line_change(height, before):
    """How much a line's ``height`` estimate changed from ``before`` (the last scan in the same
    direction, `height_estimate`, records on the last axis): `detrended_rms` of the difference."""
    return detrended_rms(height - before)


def detrended_rms(values):
    """The RMS of ``values`` (records on the last axis) about their least-squares line (a tilt,
    and an offset, are no change of the specimen's features)."""
    n = values.shape[-1]
    t = jnp.linspace(-1.0, 1.0, n, dtype=values.dtype)
    centred = values - jnp.mean(values, axis=-1, keepdims=True)
    slope = jnp.sum(centred * t, axis=-1, keepdims=True) / jnp.maximum(jnp.sum(t * t), 1.0)
    return jnp.sqrt(jnp.mean((centred - slope * t) ** 2, axis=-1))


def schedule_weight(control, scale):
    """theta in [0, 1) for a measured change ``scale`` [m] (`line_change`): 0 where the
    schedule is off (``control.adapt_height`` 0)."""
    ref = jnp.asarray(control.adapt_height)
    on = ref > 0
    scale = jnp.asarray(scale)
    tiny = jnp.asarray(1e-15, scale.dtype)  # a femtometre: below any measurable height
    z = jnp.log(jnp.maximum(scale, tiny) / jnp.where(on, ref, 1.0)) / jnp.asarray(control.adapt_width)
    return jnp.where(on, jax.nn.sigmoid(z), jnp.zeros_like(z))


def _geometric(a, b, theta):
    # a^(1-theta) b^theta, exactly a at theta 0, and safe to differentiate where b is 0
    a, b = jnp.asarray(a), jnp.asarray(b)
    ok = (a > 0) & (b > 0) & (theta > 0)
    ratio = jnp.where(ok, b, 1.0) / jnp.where(ok, a, 1.0)
    return jnp.where(ok, a * jnp.exp(theta * jnp.log(ratio)), a)


def scheduled_gains(control, theta):
    """(Kp, Ki [1/s], L) at schedule weight ``theta`` (`ADAPTED`'s order)."""
    kp = _geometric(control.kp, control.kp_tall, theta)
    ki = _geometric(control.ki, control.ki_tall, theta)
    ff = jnp.asarray(control.ff_gain)
    # L + theta (L_tall - L): exactly L where the two are equal, whatever theta
    ff = jnp.where(theta > 0, ff + theta * (jnp.asarray(control.ff_gain_tall) - ff), ff)
    return kp, ki, ff


def scheduled(control, theta):
    """``control`` with its `ADAPTED` gains at schedule weight ``theta``."""
    return dataclasses.replace(control, **dict(zip(ADAPTED, scheduled_gains(control, theta), strict=True)))


def bumpless_shift(kp_old, kp_new, error):
    """What the controller's first integral takes over when Kp changes from ``kp_old`` to
    ``kp_new`` at amplitude error ``error`` (the integral's unit), so that the output does not jump."""
    return (kp_old - kp_new) * error
