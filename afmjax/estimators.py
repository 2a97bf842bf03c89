"""Amplitude estimators of the Z loop, as pure init/update pairs.

Each estimator is a NamedTuple of two pure functions, ``init(dtype) -> state`` and
``update(state, inputs) -> (state, (amplitude, phase))``, in the style of optax, so that a scan
can carry its state. States are tuples of scalars: inside the scan's step, arrays of mixed shapes
split the fused step kernel. They work in any consistent units.

- `ideal`: A = b - sigma (eq. 3.8): reads the true sample height, so a loop built on it never
  sees the cantilever; kept to reproduce the dissertation.
- `lockin`: I/Q demodulation of the tip deflection at a drive tone, each channel through a
  cascade of ``order`` identical first-order low-pass filters of corner ``bandwidth``
  (discretised exactly for a held input: alpha = 1 - exp(-2 pi f_c dt)). A sin(theta + phi) mixes
  to X = A/2 cos(phi), Y = A/2 sin(phi) plus 2-theta terms that the filter removes.
- `peak`: half the peak-to-peak deflection over each drive period, held until the next period
  ends (a period ends when the drive phase wraps through 0).
- `sync`: period-synchronous I/Q (integrate and dump): the same products as the lock-in, averaged
  over exactly one drive period and held until the next period ends. Over a whole number of
  samples per period the average removes every harmonic of the drive exactly (discrete
  orthogonality), with a lag of about one period (half the window, half the hold) where a
  lock-in's second-order filter lags ~2 / (2 pi f_c).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp

from .errors import ParameterError

__all__ = ["Estimator", "EstimatorInputs", "ideal", "lockin", "peak", "sync", "ESTIMATORS"]

ESTIMATORS = ("ideal", "peak", "lockin", "sync")


class EstimatorInputs(NamedTuple):
    """What an estimator sees at one step: tip deflection ``z``, base ``b``, sample height
    ``sigma`` and the drive phasor (``cos``, ``sin``) of the tone it demodulates."""

    z: jnp.ndarray
    b: jnp.ndarray
    sigma: jnp.ndarray
    cos: jnp.ndarray
    sin: jnp.ndarray


class Estimator(NamedTuple):
    init: Callable
    update: Callable


def ideal() -> Estimator:
    """A = b - sigma (eq. 3.8); phase 0."""

    def init(dtype):
        return ()

    def update(state, x: EstimatorInputs):
        return state, (x.b - x.sigma, jnp.zeros_like(x.z))

    return Estimator(init, update)


def lockin(*, bandwidth: float, dt: float, order: int = 2) -> Estimator:
    """Lock-in amplifier: ``bandwidth`` corner of each low-pass stage [1/time unit of ``dt``],
    ``order`` stages (static). Amplitude 2 hypot(X, Y), phase atan2(Y, X) relative to the tone's
    own waveform (-90 deg at resonance, free)."""
    if isinstance(bandwidth, (int, float)) and not (math.isfinite(bandwidth) and bandwidth > 0):
        raise ParameterError("lockin bandwidth", bandwidth, "a frequency > 0")
    if not (isinstance(order, int) and 1 <= order <= 8):
        raise ParameterError("lockin order", order, "an integer from 1 to 8")
    if isinstance(dt, (int, float)) and not (math.isfinite(dt) and dt > 0):
        raise ParameterError("dt", dt, "a time step > 0")
    alpha = -jnp.expm1(-2.0 * jnp.pi * bandwidth * dt)  # bandwidth may be traced (tuned)

    def init(dtype):
        return (jnp.zeros((), dtype),) * (2 * order)  # stage k holds (X_k, Y_k) at 2k, 2k + 1

    def update(state, x: EstimatorInputs):
        X, Y = x.z * x.sin, x.z * x.cos
        stages = []
        for k in range(order):
            X = state[2 * k] + alpha * (X - state[2 * k])
            Y = state[2 * k + 1] + alpha * (Y - state[2 * k + 1])
            stages += [X, Y]
        return tuple(stages), (2.0 * jnp.sqrt(X * X + Y * Y), jnp.arctan2(Y, X))

    return Estimator(init, update)


def peak() -> Estimator:
    """Half peak-to-peak of ``z`` over each drive period, held; phase 0."""

    def init(dtype):
        big = jnp.asarray(1e30, dtype)
        # running max, running min, held amplitude, previous sin of the drive phase
        return (-big, big, jnp.zeros((), dtype), jnp.zeros((), dtype))

    def update(state, x: EstimatorInputs):
        hi = jnp.maximum(state[0], x.z)
        lo = jnp.minimum(state[1], x.z)
        wrapped = _wrapped(state[3], x)
        held = jnp.where(wrapped & (hi > lo), 0.5 * (hi - lo), state[2])
        hi = jnp.where(wrapped, x.z, hi)
        lo = jnp.where(wrapped, x.z, lo)
        return (hi, lo, held, x.sin), (held, jnp.zeros_like(x.z))

    return Estimator(init, update)


def _wrapped(previous_sin, x: EstimatorInputs):
    """The drive phase passed through 0 between the previous sample and this one."""
    return (previous_sin < 0) & (x.sin >= 0) & (x.cos > 0)


def sync() -> Estimator:
    """Period-synchronous demodulator: X = mean(z sin), Y = mean(z cos) over the last whole drive
    period, held until the next one ends; amplitude 2 hypot(X, Y), phase atan2(Y, X) (as
    `lockin`). Each sample stands for the step that follows it (rectangle rule); the window's
    edge, where the drive phase wraps through 0, is located inside its step by linear
    interpolation of the sine, and that step's sample is shared between the two windows in
    proportion, so that a window spans one period whatever the steps per period. A run starting
    at a phase in [0, pi/2) counts its start as an edge (the usual sine drive: its first period
    is whole). Until a whole window has been seen the held values stay the initial ones (0, or the
    free response a loop starts from)."""

    def init(dtype):
        zero = jnp.zeros((), dtype)
        # window sums of z sin and z cos, their weight in samples (negative: no edge seen yet),
        # held X and Y, the previous sample's sin of the drive phase and its two products
        return (zero, zero, jnp.asarray(-1.0, dtype), zero, zero, jnp.asarray(-1.0, dtype), zero, zero)

    def update(state, x: EstimatorInputs):
        sx, sy, weight, X, Y, prev, prev_x, prev_y = state
        edge = _wrapped(prev, x)
        # the part of the previous step after the edge (0 at the first sample of a phase-0 start)
        after = jnp.where(edge, x.sin / jnp.where(edge, x.sin - prev, 1.0), 0.0)
        dump = edge & (weight > 0)
        done = jnp.where(dump, weight - after, 1.0)
        X = jnp.where(dump, (sx - after * prev_x) / done, X)
        Y = jnp.where(dump, (sy - after * prev_y) / done, Y)
        px, py = x.z * x.sin, x.z * x.cos
        sx = jnp.where(edge, after * prev_x + px, sx + px)
        sy = jnp.where(edge, after * prev_y + py, sy + py)
        weight = jnp.where(edge, after + 1.0, jnp.where(weight > 0, weight + 1.0, weight))
        return (sx, sy, weight, X, Y, x.sin, px, py), (2.0 * jnp.sqrt(X * X + Y * Y), jnp.arctan2(Y, X))

    return Estimator(init, update)
