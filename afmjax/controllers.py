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
from .kahan import kahan_add

__all__ = ["Gains", "Controller", "PIDState", "pid", "FORMS", "STATE", "gains_for"]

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
    transfer: Callable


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


class PIDState(NamedTuple):
    """Controller state: the output ``b``, the integrals int Ki e (``i1``), int Kii e (``i2``) and
    int int Kii e (``i3``), the ``filtered`` measurement, and the Kahan compensations ``c1``..``c3``
    of the three integrals (at 1 ns samples an integral grows by ~1e-7 of itself per step, below
    float32 resolution without them). Scalars, so that the scan's step stays one fused kernel."""

    b: jnp.ndarray
    i1: jnp.ndarray
    i2: jnp.ndarray
    i3: jnp.ndarray
    filtered: jnp.ndarray
    c1: jnp.ndarray
    c2: jnp.ndarray
    c3: jnp.ndarray


STATE = len(PIDState._fields)  # slots of a controller state


def pid(
    *, setpoint, offset, limits=(-math.inf, math.inf), derivative_tau=0.0, anti_windup=True, terms=Gains._fields
) -> Controller:
    """The eq. 2.3 controller. ``setpoint`` A_r, ``offset`` b0, ``limits`` (b_min, b_max),
    ``derivative_tau`` filter time constant of the measured amplitude (0: unfiltered);
    ``terms``: the gains that may be non-zero (static, e.g. ``FORMS[form]``): the state of a
    term left out (the double integral, the derivative filter) is carried unchanged, which is
    exact for a zero gain and saves its update (batched, each state slot is a kernel of its own).

    ``init(measurement, dtype)`` -> `PIDState`; ``update(state, gains, measurement, dt)`` ->
    (state, b): one controller sample of period ``dt`` (hold b between samples for a zero-order
    hold); ``transfer(state, old, new, measurement, dt)`` -> the state for an ``update`` with
    gains ``new`` at this sample that outputs what ``old`` would have (bumpless switching).
    """
    lo, hi = limits

    def init(measurement, dtype):
        zero = jnp.zeros((), dtype)
        m, b0 = jnp.asarray(measurement, dtype), jnp.asarray(offset, dtype)
        return PIDState(b0, zero, zero, zero, m, zero, zero, zero)

    def error_and_rate(state: PIDState, measurement, dt):
        e = setpoint - measurement
        filtered, rate = state.filtered, 0.0
        if "kd" in terms:
            tau = jnp.asarray(derivative_tau)
            keep = jnp.where(tau > 0, jnp.exp(-dt / jnp.where(tau > 0, tau, 1.0)), 0.0)
            filtered = measurement + (state.filtered - measurement) * keep
            rate = (filtered - state.filtered) / dt
        return e, filtered, rate

    def transfer(state: PIDState, old: Gains, new: Gains, measurement, dt):
        e, _, rate = error_and_rate(state, measurement, dt)
        jump = (old.kp - new.kp) * e - (old.kd - new.kd) * rate
        i1, c1 = kahan_add(state.i1, jump, state.c1)
        return state._replace(i1=i1, c1=c1)

    def update(state: PIDState, gains: Gains, measurement, dt):
        e, filtered, rate = error_and_rate(state, measurement, dt)
        i1, c1 = kahan_add(state.i1, gains.ki * e * dt, state.c1)
        i2, i3, c2, c3 = state.i2, state.i3, state.c2, state.c3
        if "kii" in terms:
            r_inc = gains.kii * e * dt
            i2, c2 = kahan_add(state.i2, r_inc, state.c2)
            i3, c3 = kahan_add(state.i3, (state.i2 + r_inc) * dt, state.c3)
        raw = offset + gains.kp * e + i1 + i3 - gains.kd * rate
        b = jnp.clip(raw, lo, hi)
        if anti_windup:
            pushing = ((raw > hi) & (e > 0)) | ((raw < lo) & (e < 0))
            hold = lambda new, old: jnp.where(pushing, old, new)  # noqa: E731
            i1, c1 = hold(i1, state.i1), hold(c1, state.c1)
            if "kii" in terms:
                i2, i3, c2, c3 = hold(i2, state.i2), hold(i3, state.i3), hold(c2, state.c2), hold(c3, state.c3)
        return PIDState(b, i1, i2, i3, filtered, c1, c2, c3), b

    return Controller(init, update, transfer)
