"""Line-to-line feedforward: iterative learning control (ILC) of the base over a scan line.

A raster scans every line twice (trace, then retrace) and neighbouring lines are alike, so the
base the loop found on one line predicts the next one ahead of its edges, which no feedback gain
can (feedback waits for the error to appear). A `Profile` u(t) over a line's run is added to the
controller's output (`afmjax.loop`, ``LoopSpec.feedforward``); after each line it is updated
from that line's records:

    u_{k+1}(t) = Q_f[ u_k(t) + L d_k(t + lead) ],   d_k = f_k - mean(f_k),   f_k = b_k + e_k - u_k,

b_k the base the run recorded, e_k = A_r - A_k the amplitude error there and f_k what the
feedforward still missed: b_k + e_k is the line's height estimate (where the tip's lowest point
was: a tip pressed by e_k sat on a sample e_k higher than the base alone says; the error shows an
edge at once, the base only after the loop's lag) and f_k its part the feedback supplied. The
line mean of f_k is left to the integrator (it follows the slow axis's drift and
tilt); the lead moves the correction ahead of the feedback's lag; Q_f is a zero-phase first-order
low-pass of corner ``ff_bandwidth`` (run forward, then backward, as an offline ILC filter may),
which keeps noise and what the loop cannot follow from growing line after line. For lines alike
the error iterates as r_{k+1} = Q_f (1 - L T_lead) r_k, T the closed loop: it contracts where
|1 - L T_lead| < 1, for 0 < L < 2 at low frequency. Everything here is differentiable in the
profile, L, the lead and the corner (`afmjax.Control` ``ff_gain``, ``ff_lead``,
``ff_bandwidth``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Profile", "zero_profile", "line_profile", "profile_values", "lowpass", "learn", "record_times"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Profile:
    """A feedforward profile over a line's run: ``values`` [m] at times ``start`` + j ``spacing``
    [s] from the run's start; linear between samples, constant beyond the ends."""

    values: jnp.ndarray
    start: float
    spacing: float


def zero_profile(points: int = 2, *, start: float = 0.0, spacing: float = 1.0) -> Profile:
    """A profile of ``points`` zeros (adds nothing to the base)."""
    return Profile(jnp.zeros(points), jnp.asarray(start), jnp.asarray(spacing))


def record_times(run) -> np.ndarray:
    """The times [s] of ``run``'s trace records from the run's start (a record is the state at
    the end of its ``record_every`` steps)."""
    rows = run.n_steps // run.record_every
    return (np.arange(1, rows + 1) * run.record_every) * run.dt


def line_profile(run) -> Profile:
    """A zero profile on the grid of ``run``'s trace records, the grid `learn` keeps."""
    t = record_times(run)
    return zero_profile(t.size, start=float(t[0]), spacing=float(run.record_every * run.dt))


def profile_values(profile: Profile, times):
    """The profile at ``times`` [s] (linear, constant beyond the ends) [m]."""
    grid = profile.start + profile.spacing * jnp.arange(profile.values.shape[0], dtype=profile.values.dtype)
    return jnp.interp(times, grid, profile.values)


def lowpass(values, spacing, bandwidth):
    """Zero-phase first-order low-pass of a uniformly sampled series: exponential smoothing of
    corner ``bandwidth`` [Hz] run forward, then backward (each end starts at its own sample);
    ``bandwidth`` 0 returns ``values`` unchanged. ``spacing`` [s]."""
    bandwidth = jnp.asarray(bandwidth, values.dtype)
    on = bandwidth > 0
    a = jnp.where(on, jnp.exp(-2.0 * jnp.pi * jnp.where(on, bandwidth, 1.0) * spacing), 0.0)

    def smooth(x):
        def one(y, v):
            y = a * y + (1.0 - a) * v
            return y, y

        return jax.lax.scan(one, x[0], x)[1]

    return smooth(smooth(values)[::-1])[::-1]


def learn(profile: Profile, base, control, times, error=None) -> Profile:
    """The next line's profile from this line's: ``base`` [m] and amplitude ``error`` A_r - A [m]
    (None: 0) recorded at ``times`` [s] (a uniform grid from the run's start, `record_times`),
    the learning gain ``control.ff_gain``, lead ``control.ff_lead`` [s] and corner
    ``control.ff_bandwidth`` [Hz] (see the module); the new profile lives on the ``times`` grid."""
    times = jnp.asarray(times, base.dtype)
    u = profile_values(profile, times)
    own = base - u if error is None else base + error - u  # what the feedforward missed
    d = own - jnp.mean(own)
    ahead = jnp.interp(times + jnp.asarray(control.ff_lead, base.dtype), times, d)
    spacing = times[1] - times[0] if times.shape[0] > 1 else jnp.asarray(1.0, base.dtype)
    values = lowpass(u + jnp.asarray(control.ff_gain, base.dtype) * ahead, spacing, control.ff_bandwidth)
    return Profile(values, times[0], spacing)
