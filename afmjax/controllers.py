"""The Z controller family of eq. 2.3, C(s) = Kp + Ki/s + Kii/s^2 + Kd s, as a pure init/update
pair (optax style). P, PI, PID, PII and PIID are gain patterns of the one form (`FORMS`).

The controller acts on the amplitude error e = A_r - A and sets the base height

    b = b0 + Kp e + int Ki e + int int Kii e - Kd dA_f/dt,

so that a too small amplitude (tip pressed on the sample) raises the base. The gains sit inside
the integrals, so that a change of gains mid-run (the hybrid PID) moves the output without a
jump. The derivative acts on the measurement A, low-pass filtered with time constant
``derivative_tau`` (no kick when the set-point changes). b is clipped to the actuator range
``limits``; with ``anti_windup`` the integrators hold while the output is saturated and the
error would push it further (conditional integration). ``b0 = A_r`` with zero initial integrals
reproduces the dissertation's b = PID(e_A) started from b = A_r (eq. 3.10). Units are any
consistent set: gains in SI are Kp dimensionless, Ki in 1/s, Kii in 1/s^2, Kd in s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp

from .errors import ParameterError

__all__ = ["Gains", "Controller", "pid", "FORMS", "STATE", "gains_for"]

STATE = 8  # slots of a controller state

FORMS = {
    "p": ("kp",),
    "pi": ("kp", "ki"),
    "pid": ("kp", "ki", "kd"),
    "pii": ("kp", "ki", "kii"),
    "piid": ("kp", "ki", "kii", "kd"),
    "hybrid": ("kp", "ki", "kii", "kd"),  # two gain sets of the full form, see afmjax.loop
}


class Gains(NamedTuple):
    """Kp [-], Ki [1/s], Kii [1/s^2], Kd [s] (or the same in the caller's time unit)."""

    kp: float = 0.0
    ki: float = 0.0
    kii: float = 0.0
    kd: float = 0.0


class Controller(NamedTuple):
    init: Callable
    update: Callable


def gains_for(form: str, **given) -> Gains:
    """Gains of controller ``form`` (one of `FORMS`); a gain the form does not use must be 0."""
    if form not in FORMS:
        raise ParameterError("controller", form, f"one of {', '.join(FORMS)}")
    for name, value in given.items():
        if name not in Gains._fields:
            raise ParameterError("gain", name, f"one of {', '.join(Gains._fields)}")
        if not math.isfinite(value):
            raise ParameterError(name, value, "a finite gain")
        if value != 0 and name not in FORMS[form]:
            raise ParameterError(name, value, f"0 for a {form.upper()} controller (uses {', '.join(FORMS[form])})")
    return Gains(**given)


def pid(*, setpoint, offset, limits=(-math.inf, math.inf), derivative_tau=0.0, anti_windup=True) -> Controller:
    """The eq. 2.3 controller. ``setpoint`` A_r, ``offset`` b0, ``limits`` (b_min, b_max),
    ``derivative_tau`` filter time constant of the measured amplitude (0: unfiltered).

    ``init(measurement, dtype)`` -> state; ``update(state, gains, measurement, dt)`` ->
    (state, b): one controller sample of period ``dt`` (hold b between samples for a zero-order
    hold). State (`STATE` slots): int Ki e, int Kii e, int int Kii e, filtered measurement, b,
    then the Kahan compensations of the three integrals: at 1 ns samples an integral grows by
    ~1e-7 of itself per step, below float32 resolution without them.
    """
    lo, hi = limits

    def init(measurement, dtype):
        zero = jnp.zeros((), dtype)
        m, b0 = jnp.asarray(measurement, dtype), jnp.asarray(offset, dtype)
        return jnp.stack([zero, zero, zero, m, b0, zero, zero, zero])

    def update(state, gains: Gains, measurement, dt):
        ints, filtered, comp = state[0:3], state[3], state[5:8]
        e = setpoint - measurement
        tau = jnp.asarray(derivative_tau)
        keep = jnp.where(tau > 0, jnp.exp(-dt / jnp.where(tau > 0, tau, 1.0)), 0.0)
        new_filtered = measurement + (filtered - measurement) * keep
        rate = (new_filtered - filtered) / dt
        r_inc = gains.kii * e * dt
        increments = jnp.stack([gains.ki * e * dt, r_inc, (ints[1] + r_inc) * dt])
        d = increments - comp
        new_ints = ints + d
        new_comp = (new_ints - ints) - d
        raw = offset + gains.kp * e + new_ints[0] + new_ints[2] - gains.kd * rate
        b = jnp.clip(raw, lo, hi)
        if anti_windup:
            pushing = ((raw > hi) & (e > 0)) | ((raw < lo) & (e < 0))
            new_ints = jnp.where(pushing, ints, new_ints)
            new_comp = jnp.where(pushing, comp, new_comp)
        return jnp.concatenate([new_ints, jnp.stack([new_filtered, b]), new_comp]), b

    return Controller(init, update)
