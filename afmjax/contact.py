"""Impact laws: the exact restitution reset (eq. 3.2) and its smooth penalty counterpart.

Exact mode. When the tip-sample distance l crosses 0 from above during a step, the crossing
fraction theta of the step is located on the discrete drift, the approach speed is taken at
the crossing time (the stored velocity is the mid-step one of the semi-implicit scheme, so it
is corrected by a (theta - 1/2) dt), and an impulse J = (1 + r) s / sum_i(1/m_i) acts on
every mode (dv_i = J/m_i), so that the relative tip velocity reverses with restitution r.
The positions then move with the new velocity for the rest of the step.

Chattering (impacts accumulating at vanishing speed): if the rebound r s would be undone by the
tip's acceleration toward the sample within half a step (2 r s < |a_down| dt), the impact is
made plastic (r = 0): the tip rests on the surface and lifts off by itself once the net force
pulls it away. The remaining Zeno tail that this cuts off lasts less than one step, so the rule
converges with dt. A tip that still ends a step inside the sample (a surface rising faster than
the tip can follow, or a resting tip) is projected back onto the surface with a mass-weighted
shift and its approach velocity removed: it is carried on the surface.

Smooth mode. A Kelvin-Voigt penalty F = k_c d + c_c d' on the penetration d = max(-l, 0)
smoothed by a quadratic blend over |l| < eps (C1, exactly zero above eps), calibrated on the
tip's effective mass m_eff = 1/sum(1/m_i) so that an isolated impact has restitution
exp(-zeta pi / sqrt(1 - zeta^2)) = r and lasts ``contact_time`` (the damped half-period).
Smoothing length ``SMOOTH_EPS`` [nm].
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "SMOOTH_EPS",
    "penalty_coefficients",
    "penalty_force",
    "smooth_penetration",
    "MIN_CONTACT_STEPS",
    "impulse_fn_s",
]

SMOOTH_EPS = 0.005  # nm: well below the ~0.1-1 nm penetrations of a calibrated contact
MIN_CONTACT_STEPS = 8  # a smooth contact must be resolved by at least this many steps
_R_MIN = 1e-6  # r = 0 would need infinite damping; below this the contact is plastic anyway


def penalty_coefficients(restitution, contact_time, m_eff):
    """Spring k_c and damper c_c giving restitution r and contact duration ``contact_time``.

    Units follow the inputs (internal: nN/nm and nN us/nm for time in us, mass 1e-12 kg).
    """
    r = jnp.clip(restitution, _R_MIN, 1.0)
    log_r = jnp.log(r)
    zeta = -log_r / jnp.sqrt(jnp.pi**2 + log_r**2)
    omega_d = jnp.pi / contact_time
    omega_n = omega_d / jnp.sqrt(1.0 - zeta**2)
    return m_eff * omega_n**2, 2.0 * zeta * m_eff * omega_n


def smooth_penetration(l, eps=SMOOTH_EPS):
    """Penetration d = max(-l, 0) smoothed over |l| < eps by a quadratic blend, and d'(-l).

    C1 with zero force beyond eps above the surface; polynomial (no exp/log), which keeps the
    step loop one compiled kernel on CPU. Returns (d, gate) with gate = dd/d(-l) in [0, 1].
    """
    x = -l
    inside = jnp.clip(x + eps, 0.0, 2.0 * eps)
    blend = inside**2 / (4.0 * eps)
    depth = jnp.where(x >= eps, x, blend)
    gate = jnp.where(x >= eps, 1.0, inside / (2.0 * eps))
    return depth, gate


def penalty_force(l, l_rate, k_c, c_c, eps=SMOOTH_EPS):
    """Kelvin-Voigt penalty k_c d + c_c d' on the smoothed penetration; finite gradients for
    every l."""
    depth, gate = smooth_penetration(l, eps)
    return k_c * depth - c_c * gate * l_rate


def impulse_fn_s(params, approach_speed):
    """The impulse [fN s] of exact-mode impacts whose approach speeds sum to ``approach_speed``
    (internal velocity units, as the window sums carry it): J = (1 + r) m_eff s each, m_eff the
    tip's mass for an impulse, 1 / sum(1/m_i) (``params`` an `afmjax.Params`; a plastic resting
    contact, r = 0, counts as r: an upper bound there)."""
    from . import units
    from .params import modal_mass

    m_eff = 1.0 / jnp.sum(1.0 / jnp.asarray(modal_mass(params)))  # [kg]
    return (1.0 + params.restitution) * m_eff * approach_speed * units.VELOCITY / 1e-15
