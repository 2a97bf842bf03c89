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

__all__ = ["Layout", "impulse", "initial_state", "interaction", "project_onto_surface", "step", "tip_distance"]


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


def interaction(model: Model, surface, y, n, *, layout: Layout, mode: str, impact: str, force_model: str):
    """Tip-sample force (with the smooth penalty where it applies), drive force and distance
    at t_n for state ``y``: (force [nN], drive [nN], l [nm]). Shared by the step and the
    observables, so both see the same force."""
    t = n.astype(model.dt.dtype) * model.dt
    z, v = y[layout.z], y[layout.v]
    l = tip_distance(model, jnp.sum(z), y[layout.sigma])
    hertz = _hertz_here(model, surface, surf.position(surface, t))
    force = interaction_force(l, hr6=model.hr6, a0=model.a0, hertz=hertz, model=force_model)
    if impact == "reset" and mode == "smooth":
        force = force + penalty_force(l, jnp.sum(v) - y[layout.sigma_rate], model.k_c, model.c_c)
    drive = jnp.sum(model.drive_force * y[layout.sin])
    return force, drive, l


def _advance(model: Model, surface, y, n, *, layout: Layout, mode: str, impact: str, force_model: str):
    """The step without the impact law. Returns the free new state pieces and what the reset
    needs: (z, v, comp, cos, sin, phasor comp, sigma, sigma rate, kick acceleration, l_n,
    the sample's mean rate over the step)."""
    dt = model.dt
    z, v, comp = y[layout.z], y[layout.v], y[layout.comp]
    c, s, pcomp = y[layout.cos], y[layout.sin], y[layout.phasor_comp]
    t = n.astype(dt.dtype) * dt
    force, drive, l = interaction(model, surface, y, n, layout=layout, mode=mode, impact=impact,
                                  force_model=force_model)

    # kick (damping at the mid-step velocity, closed form) then drift
    acc = (-model.w2 * z + (drive + force) * model.invm - model.g * v) * model.kick_den
    zv = jnp.concatenate([z, v])
    zv_new, comp_new = _kahan_add(zv, jnp.concatenate([dt * (v + dt * acc), dt * acc]), comp)

    # drive phasor: rotate by w dt, then a first-order renormalisation
    cs = jnp.concatenate([c, s])
    turn = jnp.concatenate([-(c * model.rot_omc + s * model.rot_sin), -(s * model.rot_omc - c * model.rot_sin)])
    cs_new, pcomp_new = _kahan_add(cs, turn, pcomp)
    c_new, s_new = cs_new[: c.shape[0]], cs_new[c.shape[0] :]
    norm = 1.5 - 0.5 * (c_new**2 + s_new**2)

    sigma_new, sigma_rate_new = _sample(surface, t + dt)
    # the sample's mean velocity over the step, analytic: a difference of heights would lose
    # ~3e-4 of the approach speed to float32 cancellation at 1 ns steps
    rate_mid = 0.5 * (y[layout.sigma_rate] + sigma_rate_new)
    return (zv_new[layout.z], zv_new[layout.v], comp_new, c_new * norm, s_new * norm, pcomp_new, sigma_new,
            sigma_rate_new, acc, l, rate_mid)


def step(model: Model, surface, y, n, *, layout: Layout, mode: str, impact: str, force_model: str):
    """Advance ``y`` from t_n = n dt to t_{n+1}.

    Returns the new packed state and the step's impact record (hit, theta, speed): 1 if a
    non-resting impact happened, its crossing time as a fraction of the step, its approach speed
    [nm/us] (zeros without the exact reset). ``mode``: 'exact' (reset law with located crossing)
    or 'smooth' (penalty contact); ``impact``: 'reset' (the mode's impact law) or 'none'.
    """
    opts = dict(layout=layout, mode=mode, impact=impact, force_model=force_model)
    z, v, comp, c, s, pcomp, sigma, rate, acc, l, rate_mid = _advance(model, surface, y, n, **opts)
    if impact == "reset" and mode == "exact":
        z, v, events = _reset(model, l, z, v, acc, rate_mid, sigma)
        events = jnp.stack(events)
    else:
        events = jnp.zeros(3, model.dt.dtype)
    return jnp.concatenate([z, v, comp, c, s, pcomp, jnp.stack([sigma, rate])]), events


def impulse(model: Model, surface, y, n, *, layout: Layout, mode: str, impact: str, force_model: str):
    """Velocity change (N,) that the impact law gave each mode in the step from ``y`` at t_n.

    Recomputed from the state before the step, for the energy accounting, rather than emitted:
    a vector output of the step splits the loop body into many kernels (`afmjax.simulation`)."""
    if not (impact == "reset" and mode == "exact"):
        return jnp.zeros(layout.n_modes, model.dt.dtype)
    opts = dict(layout=layout, mode=mode, impact=impact, force_model=force_model)
    z, v, _, _, _, _, sigma, _, acc, l, rate_mid = _advance(model, surface, y, n, **opts)
    _, v_after, _ = _reset(model, l, z, v, acc, rate_mid, sigma)
    return v_after - v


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


def _reset(model: Model, l, z_new, v_new, acc, sigma_rate, sigma_new):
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
    v_new = v_new + dv
    z_new = z_new + (1.0 - theta) * dt * dv

    # still inside (surface rising faster than the tip, or resting): carry the tip on the surface
    l_end = tip_distance(model, jnp.sum(z_new), sigma_new)
    inside = l_end < 0
    share = model.invm * model.m_eff
    z_new = z_new + jnp.where(inside, -l_end, 0.0) * share
    rel = jnp.sum(v_new) - sigma_rate
    dv2 = jnp.where(inside & (rel < 0), -rel, 0.0) * share
    v_new = v_new + dv2

    hit = (cross & ~resting).astype(dt.dtype)
    return z_new, v_new, (hit, theta, speed)
