"""Q-control with the free amplitude kept: the instrument's usual way of running it.

Velocity feedback -G m_1 w_1 z' (`Params.q_gain`, no delay) sets mode 1's effective quality
factor to Q_eff = Q_1 / (1 + G Q_1). With the drive left as it was, the free amplitude at
resonance drops by Q_eff / Q_1; an operator raises the drive until the free amplitude is the old
one again, so that the set-point A_r = ratio x A_f means the same oscillation. `q_controlled`
does both: it sets G for a requested Q_eff and scales the first tone's drive so that its linear
free response on mode 1 is again ``drive_amplitude``. The field ``drive_amplitude`` then holds
the drive calibrated without Q-control (its meaning in `Params`), so a loop must be told A_f
(`Control.free_amplitude`, which `free_amplitude` gives). Traced values welcome: Q_eff can be
tuned.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .errors import ParameterError
from .params import Params

__all__ = ["q_controlled", "free_amplitude", "q_gain_for"]


def q_gain_for(params: Params, q_effective):
    """The gain G [-] that gives mode 1 the effective quality factor ``q_effective``."""
    return 1.0 / q_effective - 1.0 / jnp.asarray(params.Q)[0]


def free_amplitude(params: Params):
    """A_f [m]: the first tone's free amplitude as calibrated (``drive_amplitude[0]``)."""
    return jnp.asarray(params.drive_amplitude)[0]


def q_controlled(params: Params, q_effective) -> Params:
    """``params`` with Q-control at effective quality factor ``q_effective`` [-] on mode 1 and the
    first tone's drive raised (or lowered) so that its free amplitude on mode 1 stays
    ``drive_amplitude[0]``: the force ratio |w^2 - w_d^2 + i w w_d / Q_eff| / |... / Q| at the
    tone, exact for one mode and at the tone (other modes see the same force, far from their
    resonances). ``q_delay`` must be 0. Read A_f with `free_amplitude` on the params given here,
    not on the result."""
    if isinstance(q_effective, (int, float)) and not q_effective > 0:
        raise ParameterError("q_effective", q_effective, "an effective quality factor > 0")
    if isinstance(params.q_delay, (int, float)) and params.q_delay != 0:
        raise ParameterError("q_delay", params.q_delay, "0 for Q-control with the free amplitude kept")
    w = 2.0 * jnp.pi * jnp.asarray(params.f)[0]
    wd = 2.0 * jnp.pi * jnp.asarray(params.drive_frequency)[0]
    Q = jnp.asarray(params.Q)[0]
    detune = (w - wd) * (w + wd)
    scale = jnp.hypot(detune, w * wd / q_effective) / jnp.hypot(detune, w * wd / Q)
    drive = jnp.asarray(params.drive_amplitude)
    drive = drive.at[0].multiply(scale)
    gain = q_gain_for(params, q_effective)
    if not isinstance(gain, jax.core.Tracer):
        # a concrete gain stays a Python scalar, like the preset's 0.0, so that runs at a fixed
        # Q_eff share the compiled programs of runs without Q-control (same float32 value)
        gain = float(gain)
    return dataclasses.replace(params, q_gain=gain, drive_amplitude=drive)
