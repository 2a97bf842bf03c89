"""The cantilever model in internal units, derived from SI `Params` inside the trace.

`build_model` is differentiable in every numeric field of `Params` (so `grad` w.r.t. Q or the
base flows through it) and is evaluated once per simulation, outside the scan body.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from . import units
from .contact import penalty_coefficients
from .forces import effective_modulus, hertz_coefficient
from .params import Params

__all__ = ["Model", "build_model", "free_response", "free_lockin", "BOLTZMANN"]

BOLTZMANN = 1.380649e-23  # J/K (exact, SI 2019)


class Model(NamedTuple):
    """Per-step constants in internal units (nm, us, 1e-12 kg, nN). Shapes: (N,) or (K,)."""

    dt: jnp.ndarray
    m: jnp.ndarray  # modal masses
    invm: jnp.ndarray
    omega: jnp.ndarray  # omega_i
    w2: jnp.ndarray  # omega_i^2
    g: jnp.ndarray  # omega_i / Q_i
    kick_den: jnp.ndarray  # 1 / (1 + g dt / 2): damping taken at the mid-step velocity
    drive_force: jnp.ndarray  # (K,) force amplitude of each tone
    drive_omega: jnp.ndarray  # (K,)
    drive_phase: jnp.ndarray  # (K,)
    rot_omc: jnp.ndarray  # (K,) 1 - cos(w dt), written 2 sin^2(w dt / 2) for float32 accuracy
    rot_sin: jnp.ndarray  # (K,) sin(w dt)
    hr6: jnp.ndarray  # H R / 6
    a0: jnp.ndarray
    hertz: jnp.ndarray  # (4/3) E* sqrt(R) for the uniform sample
    sqrt_R: jnp.ndarray
    tip_compliance: jnp.ndarray  # (1 - nu_t^2) / E_t
    sample_poisson: jnp.ndarray  # 1 - nu_s^2
    restitution: jnp.ndarray
    m_eff: jnp.ndarray  # 1 / sum(1/m_i): the tip's mass for an impulse
    k_c: jnp.ndarray  # smooth penalty spring
    c_c: jnp.ndarray  # smooth penalty damper
    base: jnp.ndarray
    q_control: jnp.ndarray  # Q-control force per unit tip velocity, G m_1 w_1 cos(w_d tau)
    q_control_z: jnp.ndarray  # ... per unit tip deflection, G m_1 w_1 w_d sin(w_d tau) (the delay's phase shift)
    visc: jnp.ndarray  # eta sqrt(R): the viscous contact force is visc sqrt(a0 - l) per unit approach speed
    visc_share: jnp.ndarray  # sum_i kick_den_i / m_i: the tip's implicit response to a force at the mid step
    kT: jnp.ndarray  # k_B T, the thermal energy
    # (N,) std of the thermal force held over one step, sqrt(2 k_B T m w / (Q dt)); a draw held over
    # `Run.noise_hold` steps comes scaled by 1/sqrt(hold) (`afmjax.noise.draws`), the density the same
    thermal_force: jnp.ndarray
    detector_std: jnp.ndarray  # std of the detector noise sample, density / sqrt(2 dt)


def build_model(params: Params, dt_s, dtype) -> Model:
    """Internal-unit constants for ``params`` and time step ``dt_s`` [s], cast to ``dtype``.

    Derived quantities are formed in the input precision (float64 numpy when concrete) and cast
    once, so float32 runs see correctly rounded constants.
    """
    L, T, M, P = units.LENGTH, units.TIME, units.MASS, units.PRESSURE
    c = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
    two_pi = 2.0 * jnp.pi
    w = two_pi * jnp.asarray(params.f) * T
    m = jnp.asarray(params.k) / (two_pi * jnp.asarray(params.f)) ** 2 / M
    g = w / jnp.asarray(params.Q)
    dt = jnp.asarray(dt_s) / T
    wd = two_pi * jnp.asarray(params.drive_frequency) * T
    K = wd.shape[0]
    # tone k is calibrated on mode k: free amplitude A_k there (eq. 3.3 / eq. 3.5)
    w_own, g_own, m_own = w[:K], g[:K], m[:K]
    # (w - wd)(w + wd), not w^2 - wd^2: exactly 0 at resonance whatever the rounding of squares
    gain = jnp.sqrt(((w_own - wd) * (w_own + wd)) ** 2 + (g_own * wd) ** 2)
    drive_force = m_own * jnp.asarray(params.drive_amplitude) / L * gain
    R = params.R / L
    E_star = effective_modulus(params.E_tip, params.nu_tip, params.E_sample, params.nu_sample) / P
    invm = 1.0 / m
    kick_den = 1.0 / (1.0 + 0.5 * g * dt)
    # fluctuation-dissipation: one-sided force density 4 k_B T c_i, c_i = m_i w_i / Q_i; a force held
    # over a step of dt with variance S / (2 dt) gives each step's impulse its exact variance 2 k_B T c dt
    kT = BOLTZMANN * params.temperature / units.ENERGY
    thermal = jnp.sqrt(2.0 * kT * m * g / dt)
    m_eff = 1.0 / jnp.sum(invm)
    k_c, c_c = penalty_coefficients(params.restitution, params.contact_time / T, m_eff)
    return Model(
        dt=c(dt),
        m=c(m),
        invm=c(invm),
        omega=c(w),
        w2=c(w**2),
        g=c(g),
        kick_den=c(kick_den),
        drive_force=c(drive_force),
        drive_omega=c(wd),
        drive_phase=c(params.drive_phase),
        rot_omc=c(2.0 * jnp.sin(0.5 * wd * dt) ** 2),
        rot_sin=c(jnp.sin(wd * dt)),
        hr6=c(params.H / units.ENERGY * R / 6.0),
        a0=c(params.a0 / L),
        hertz=c(hertz_coefficient(E_star, R)),
        sqrt_R=c(jnp.sqrt(R)),
        tip_compliance=c((1.0 - params.nu_tip**2) / (params.E_tip / P)),
        sample_poisson=c(1.0 - params.nu_sample**2),
        restitution=c(params.restitution),
        m_eff=c(m_eff),
        k_c=c(k_c),
        c_c=c(c_c),
        base=c(params.base / L),
        q_control=c(params.q_gain * m[0] * w[0] * jnp.cos(wd[0] * params.q_delay / T)),
        q_control_z=c(params.q_gain * m[0] * w[0] * wd[0] * jnp.sin(wd[0] * params.q_delay / T)),
        visc=c(params.eta / (P * T) * jnp.sqrt(R)),
        visc_share=c(jnp.sum(kick_den * invm)),
        kT=c(kT),
        thermal_force=c(thermal),
        detector_std=c(params.detector_noise / jnp.sqrt(2.0 * jnp.asarray(dt_s)) / L),
    )


def free_response(model: Model, t):
    """Linear steady-state deflection and velocity of every mode at time ``t`` (internal units).

    Mode i answers tone k with z = (F_k/m_i) Im(G e^{i(w_k t + psi_k)}), G = 1/(w_i^2 - w_k^2 +
    i g_i w_k). Returns (z, v), each shape (N,).
    """
    wd = model.drive_omega[None, :]
    re = (model.omega[:, None] - wd) * (model.omega[:, None] + wd)
    im = model.g[:, None] * wd
    den = re**2 + im**2
    G_re, G_im = re / den, -im / den
    ph = wd * t + model.drive_phase[None, :]
    amp = model.drive_force[None, :] * model.invm[:, None]
    cs, sn = jnp.cos(ph), jnp.sin(ph)
    z = jnp.sum(amp * (G_re * sn + G_im * cs), axis=1)
    v = jnp.sum(amp * wd * (G_re * cs - G_im * sn), axis=1)
    return z, v


def free_lockin(model: Model, k: int):
    """Lock-in values (X, Y) = (A/2 cos phi, A/2 sin phi) of the linear free tip response to tone
    ``k`` (the steady state a 'free' start begins in)."""
    wd = model.drive_omega[k]
    re = (model.omega - wd) * (model.omega + wd)
    im = model.g * wd
    amp = model.drive_force[k] * model.invm / (re**2 + im**2)
    X, Y = jnp.sum(amp * re), jnp.sum(-amp * im)  # sum_i F/m_i G_i, G = (re - i im)/(re^2 + im^2)
    return 0.5 * X, 0.5 * Y
