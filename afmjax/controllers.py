"""The Z controller family of eq. 2.3, C(s) = Kp + Ki/s + Kii/s^2 + Kd s, as a pure init/update
pair (optax style). P, PI, PID, PII and PIID are gain patterns of the one form (`FORMS`).

The controller acts on the amplitude error e = A_r - A and sets the base height

    b = b0 + Kp e + Ki int e + Kii int int e - Kd dA_f/dt,

so that a too small amplitude (tip pressed on the sample) raises the base. The derivative acts on
the measurement A, low-pass filtered with time constant ``derivative_tau`` (no kick when the
set-point changes); b is clipped to the actuator range ``limits``; with ``anti_windup`` the
integrators hold while the output is saturated and the error would push it further (conditional
integration). ``b0 = A_r`` with zero initial integrals reproduces the dissertation's
b = PID(e_A) started from b = A_r (eq. 3.10). Units are any consistent set: gains in SI are Kp
dimensionless, Ki in 1/s, Kii in 1/s^2, Kd in s. Not yet wired into `afmjax.simulate` (the
closed-loop issue).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp

from .errors import ParameterError

__all__ = ["Gains", "Controller", "pid", "FORMS", "gains_for"]

FORMS = {
    "p": ("kp",),
    "pi": ("kp", "ki"),
    "pid": ("kp", "ki", "kd"),
    "pii": ("kp", "ki", "kii"),
    "piid": ("kp", "ki", "kii", "kd"),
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
    hold). State: (int e, int int e, filtered measurement, b).
    """
    lo, hi = limits

    def init(measurement, dtype):
        m = jnp.asarray(measurement, dtype)
        return jnp.stack([jnp.zeros((), dtype), jnp.zeros((), dtype), m, jnp.asarray(offset, dtype)])

    def update(state, gains: Gains, measurement, dt):
        i1, i2, filtered, _ = state[0], state[1], state[2], state[3]
        e = setpoint - measurement
        tau = jnp.asarray(derivative_tau)
        keep = jnp.where(tau > 0, jnp.exp(-dt / jnp.where(tau > 0, tau, 1.0)), 0.0)
        new_filtered = measurement + (filtered - measurement) * keep
        rate = (new_filtered - filtered) / dt
        i1_new = i1 + e * dt
        i2_new = i2 + i1_new * dt
        raw = offset + gains.kp * e + gains.ki * i1_new + gains.kii * i2_new - gains.kd * rate
        b = jnp.clip(raw, lo, hi)
        if anti_windup:
            pushing = ((raw > hi) & (e > 0)) | ((raw < lo) & (e < 0))
            i1_new = jnp.where(pushing, i1, i1_new)
            i2_new = jnp.where(pushing, i2, i2_new)
        return jnp.stack([i1_new, i2_new, new_filtered, b]), b

    return Controller(init, update)
