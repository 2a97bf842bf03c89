"""Gains that retune themselves from line to line: a schedule over the height the loop measured.

A loop with ``LoopSpec.adapt`` runs every scan of a raster (`afmjax.raster`) with gains set
from the scan before it. From that scan's records of the base b and the amplitude error
e = A_r - A (both measured by the instrument; never the true surface) it takes the height
estimate h = b + e (the one `afmjax.feedforward` learns from), removes its least-squares line
(the tilt the integrator follows anyway) and keeps its RMS s [m]: the height scale of what the
tip just crossed. Then

    theta = sigmoid(ln(s / adapt_height) / adapt_width)                  in (0, 1)
    Kp = Kp_flat^(1 - theta) Kp_tall^theta,   Ki likewise,
    L  = (1 - theta) L_flat + theta L_tall                               (feedforward gain)

`afmjax.Control`'s ``kp``, ``ki``, ``ff_gain`` are the flat set, ``kp_tall``, ``ki_tall``,
``ff_gain_tall`` the tall set, ``adapt_height`` [m] the scale half way between them and
``adapt_width`` the schedule's width in natural-log units of s.

Why the height scale: it is a property of the specimen, nearly independent of the gains that
measured it, so the schedule has no line-to-line loop of its own that could go unstable (a
schedule on the error would: gains up, error down, gains down). Why two sets: on low features
the feedback can be gentle and the feedforward learned from the line before does most of the
work; over tall features that change from line to line (particles: each line crosses them at
another chord) the last line's profile mispredicts, and a tip that falls off a tall edge comes
back only as fast as the integral gain drives it (the error saturates at A_f - A_r).

Bounds: every scheduled gain lies between its two set values (a geometric or linear blend), so a
loop is as bounded as its two sets. Bumpless: at a change of Kp, the change of the P term at the
scan's last error moves into the controller's integral, so the command does not jump (as the
hybrid's switch, `afmjax.controllers`). The first scan runs with the flat set (the loop engaged
over a flat). With ``adapt_height`` 0 the schedule is off: theta = 0 and every gain is the flat
set's, and the loop runs bit for bit as the fixed one with those gains as arrays (as the tuners
pass them; gains given as Python numbers a fixed loop converts in double precision).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["ADAPTED", "height_scale", "schedule_weight", "scheduled", "scheduled_gains", "bumpless_shift"]

ADAPTED = ("kp", "ki", "ff_gain")  # the Control fields the schedule sets, in `scheduled_gains`' order


def height_scale(base, estimate, setpoint):
    """The RMS of a scan's height estimate b + (A_r - A) about its least-squares line, over its
    records (last axis): ``base`` b, ``estimate`` A, ``setpoint`` A_r, all in one length unit,
    which the result is in."""
    h = base + (setpoint - estimate)
    n = h.shape[-1]
    t = jnp.linspace(-1.0, 1.0, n, dtype=h.dtype)
    centred = h - jnp.mean(h, axis=-1, keepdims=True)
    slope = jnp.sum(centred * t, axis=-1, keepdims=True) / jnp.maximum(jnp.sum(t * t), 1.0)
    return jnp.sqrt(jnp.mean((centred - slope * t) ** 2, axis=-1))


def schedule_weight(control, scale):
    """theta in [0, 1) for a measured height ``scale`` [m] (`height_scale`): 0 where the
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
    ff = jnp.where(theta > 0, (1.0 - theta) * ff + theta * jnp.asarray(control.ff_gain_tall), ff)
    return kp, ki, ff


def scheduled(control, theta):
    """``control`` with its `ADAPTED` gains at schedule weight ``theta``."""
    return dataclasses.replace(control, **dict(zip(ADAPTED, scheduled_gains(control, theta), strict=True)))


def bumpless_shift(kp_old, kp_new, error):
    """What the controller's first integral takes over when Kp changes from ``kp_old`` to
    ``kp_new`` at amplitude error ``error`` (the integral's unit), so that the output does not jump."""
    return (kp_old - kp_new) * error
