"""One fixed step of the semi-implicit (symplectic) Euler scheme, as a pure function.

State vector ``y`` (one array, so reverse-mode scans stay cheap on CPU; jax issue 40150):

    y = [z (N), v (N), Kahan compensations of z and v (2N), cos th (K), sin th (K),
         compensations of cos th and sin th (2K), sigma, sigma_rate]

z_i are modal deflections [nm], v_i the modal velocities [nm/us] at the half step before the
current time (kick-drift form: v_{n+1/2} = v_{n-1/2} + dt a(z_n), z_{n+1} = z_n + dt v_{n+1/2};
the positions are those of Stormer-Verlet, second order). Sums that add a small increment to a
large value each step carry a Kahan compensation: in float32 a 1 ns step adds ~1e-4 of z per step, and uncompensated rounding then
drifts the phase measurably over 1e5 steps (the same holds for v and the phasor). Damping uses the mean of the old and
new velocity, solved in closed form. The drive phase th_k = w_k t + psi_k is a phasor rotated by
a fixed angle each step and renormalised, which removes per-step sin/cos.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import surfaces as surf
from .contact import penalty_force
from .forces import interaction_force
from .model import Model, free_response

__all__ = ["Layout", "StepOut", "initial_state", "project_onto_surface", "step", "tip_distance"]


class Layout(NamedTuple):
    """Slices of the packed state vector for N modes and K tones."""

    n_modes: int
    n_tones: int

    @property
    def z(self):
        return slice(0, self.n_modes)

    @property
    def v(self):
        return slice(self.n_modes, 2 * self.n_modes)

    @property
    def comp(self):  # compensation of (z, v)
        return slice(2 * self.n_modes, 4 * self.n_modes)

    @property
    def cos(self):
        o = 4 * self.n_modes
        return slice(o, o + self.n_tones)

    @property
    def sin(self):
        o = 4 * self.n_modes + self.n_tones
        return slice(o, o + self.n_tones)

    @property
    def phasor_comp(self):  # compensation of (cos, sin)
        o = 4 * self.n_modes + 2 * self.n_tones
        return slice(o, o + 2 * self.n_tones)

    @property
    def sigma(self):
        return 4 * self.n_modes + 4 * self.n_tones

    @property
    def sigma_rate(self):
        return self.sigma + 1

    @property
    def size(self):
        return self.sigma + 2


class StepOut(NamedTuple):
    """What one step exposes to the running reductions (values at the start time t_n)."""

    z_tip: jnp.ndarray  # sum_i z_i
    z_modes: jnp.ndarray  # (N,)
    distance: jnp.ndarray  # l = b + z - sigma
    force: jnp.ndarray  # tip-sample force (incl. smooth penalty) [nN]
    drive: jnp.ndarray  # drive force [nN]
    v_mid: jnp.ndarray  # (N,) modal velocity at t_n (mean of the two half-step values)
    impact: jnp.ndarray  # 1.0 if a (non-resting) impact happened in this step
    impact_fraction: jnp.ndarray  # crossing time within the step, in steps (theta)
    impact_speed: jnp.ndarray  # approach speed at the crossing [nm/us]
    impulse_work: jnp.ndarray  # (N,) work of reset/projection impulses on each mode [aJ]
    cos: jnp.ndarray  # (K,) drive phasor at t_n
    sin: jnp.ndarray


def tip_distance(model: Model, z_tip, sigma):
    return model.base + z_tip - sigma


def initial_state(model: Model, surface, layout: Layout, start: str):
    """State at t = 0: 'rest' (all modes at zero deflection and velocity) or 'free' (the
    steady linear free oscillation, velocities taken at t = -dt/2 as the scheme stores them)."""
    dtype = model.dt.dtype
    if start == "rest":
        z = jnp.zeros(layout.n_modes, dtype)
        v = jnp.zeros(layout.n_modes, dtype)
    elif start == "free":
        z, _ = free_response(model, jnp.zeros((), dtype))
        _, v = free_response(model, -0.5 * model.dt)
    else:
        raise ValueError(f"unknown start {start!r}")
    ph = model.drive_phase
    sigma0, rate0 = _sample(surface, jnp.zeros((), dtype))
    zeros = jnp.zeros(2 * (layout.n_modes + layout.n_tones), dtype)
    parts = [z, v, zeros[: 2 * layout.n_modes], jnp.cos(ph), jnp.sin(ph), zeros[2 * layout.n_modes :]]
    return jnp.concatenate(parts + [jnp.stack([sigma0, rate0])]).astype(dtype)


def _hertz_here(model: Model, surface, x):
    if not surface.has_material:
        return model.hertz
    E_s = surf.modulus(surface, x)
    E_star = 1.0 / (model.tip_compliance + model.sample_poisson / E_s)
    return (4.0 / 3.0) * E_star * model.sqrt_R


def step(model: Model, surface, y, n, *, layout: Layout, mode: str, impact: str, force_model: str):
    """Advance ``y`` from t_n = n dt to t_{n+1}. Returns (y_next, StepOut).

    ``mode``: 'exact' (reset law with located crossing) or 'smooth' (penalty contact);
    ``impact``: 'reset' (apply the impact law of the mode) or 'none' (interaction forces only).
    """
    dt = model.dt
    z, v, comp = y[layout.z], y[layout.v], y[layout.comp]
    c, s, pcomp = y[layout.cos], y[layout.sin], y[layout.phasor_comp]
    sigma, sigma_rate = y[layout.sigma], y[layout.sigma_rate]
    t = n.astype(dt.dtype) * dt

    z_tip = jnp.sum(z)
    l = tip_distance(model, z_tip, sigma)
    x = surf.position(surface, t)
    force = interaction_force(l, hr6=model.hr6, a0=model.a0, hertz=_hertz_here(model, surface, x), model=force_model)
    if impact == "reset" and mode == "smooth":
        force = force + penalty_force(l, jnp.sum(v) - sigma_rate, model.k_c, model.c_c)
    drive = jnp.sum(model.drive_force * s)

    # kick (damping at the mid-step velocity, closed form) then drift
    acc = (-model.w2 * z + (drive + force) * model.invm - model.g * v) * model.kick_den
    zv = jnp.concatenate([z, v])
    zv_new, comp_new = _kahan_add(zv, jnp.concatenate([dt * (v + dt * acc), dt * acc]), comp)
    z_new, v_new = zv_new[layout.z], zv_new[layout.v]
    v_mid = 0.5 * (v + v_new)

    # drive phasor: rotate by w dt, then a first-order renormalisation
    cs = jnp.concatenate([c, s])
    turn = jnp.concatenate([-(c * model.rot_omc + s * model.rot_sin), -(s * model.rot_omc - c * model.rot_sin)])
    cs_new, pcomp_new = _kahan_add(cs, turn, pcomp)
    c_new, s_new = cs_new[: c.shape[0]], cs_new[c.shape[0] :]
    norm = 1.5 - 0.5 * (c_new**2 + s_new**2)
    c_new, s_new = c_new * norm, s_new * norm

    sigma_new, sigma_rate_new = _sample(surface, t + dt)
    # the sample's mean velocity over the step, analytic: a difference of heights would lose
    # ~3e-4 of the approach speed to float32 cancellation at 1 ns steps
    sigma_rate_mid = 0.5 * (sigma_rate + sigma_rate_new)

    zero = jnp.zeros((), dt.dtype)
    hit, hit_theta, hit_speed = zero, zero, zero
    work = jnp.zeros_like(z)
    if impact == "reset" and mode == "exact":
        z_new, v_new, hit, hit_theta, hit_speed, work = _reset(model, l, z_new, v_new, acc, sigma_rate_mid, sigma_new, t)

    tail = jnp.stack([sigma_new, sigma_rate_new])
    y_new = jnp.concatenate([z_new, v_new, comp_new, c_new, s_new, pcomp_new, tail])
    out = StepOut(z_tip, z, l, force, drive, v_mid, hit, hit_theta, hit_speed, work, c, s)
    return y_new, out


def _kahan_add(x, dx, comp):
    """x + dx with Kahan compensation ``comp``; returns (sum, new compensation)."""
    d = dx - comp
    total = x + d
    return total, (total - x) - d


def project_onto_surface(model: Model, y, layout: Layout):
    """Move a tip that starts inside the sample onto its surface (mass-weighted, as `_reset`)."""
    z = y[layout.z]
    l = tip_distance(model, jnp.sum(z), y[layout.sigma])
    shift = jnp.where(l < 0, -l, 0.0) * model.invm * model.m_eff
    return y.at[layout.z].add(shift)


def _sample(surface, t):
    """Sample height under the tip at time ``t`` and its rate of change."""
    return jax.jvp(lambda tt: surf.height(surface, surf.position(surface, tt)), (t,), (jnp.ones_like(t),))


def _reset(model: Model, l, z_new, v_new, acc, sigma_rate, sigma_new, t):
    """Exact impact law inside the step (see `afmjax.contact`) and projection onto the surface."""
    dt = model.dt
    l_new = tip_distance(model, jnp.sum(z_new), sigma_new)
    cross = (l >= 0) & (l_new < 0)
    gap = jnp.where(cross, l - l_new, 1.0)
    theta = jnp.where(cross, l / gap, 0.0)
    a_tip = jnp.sum(acc)
    u_c = jnp.sum(v_new) - sigma_rate + a_tip * (theta - 0.5) * dt  # relative velocity at the crossing
    speed = jnp.maximum(-u_c, 0.0)
    resting = 2.0 * model.restitution * speed < jnp.maximum(-a_tip, 0.0) * dt
    r_eff = jnp.where(resting, 0.0, model.restitution)
    J = jnp.where(cross, (1.0 + r_eff) * speed * model.m_eff, 0.0)
    dv = J * model.invm
    v_cross = v_new + acc * (theta - 0.5) * dt
    work = model.m * dv * (v_cross + 0.5 * dv)
    v_new = v_new + dv
    z_new = z_new + (1.0 - theta) * dt * dv

    # still inside (surface rising faster than the tip, or resting): carry the tip on the surface
    l_end = tip_distance(model, jnp.sum(z_new), sigma_new)
    inside = l_end < 0
    share = model.invm * model.m_eff
    z_new = z_new + jnp.where(inside, -l_end, 0.0) * share
    rel = jnp.sum(v_new) - sigma_rate
    dv2 = jnp.where(inside & (rel < 0), -rel, 0.0) * share
    work = work + model.m * dv2 * (v_new + 0.5 * dv2)
    v_new = v_new + dv2

    hit = (cross & ~resting).astype(dt.dtype)
    return z_new, v_new, hit, theta, speed, work
