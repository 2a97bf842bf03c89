"""Tip-sample force laws F(l) (eq. 3.4 and Table 2.1), positive = repulsive (pushes the tip up).

All functions work in any consistent unit system; the scan calls them in internal units
(nm, nN). Branches are written with the "double where" so that gradients stay finite on the
branch not taken (l -> 0 in the van der Waals term, a0 - l < 0 in the Hertz term).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["effective_modulus", "hertz_coefficient", "interaction_force", "contact_damping", "FORCE_MODELS"]

FORCE_MODELS = ("dmt", "hertz", "vdw")


def effective_modulus(E_tip, nu_tip, E_sample, nu_sample):
    """E* from 1/E* = (1 - nu_t^2)/E_t + (1 - nu_s^2)/E_s."""
    return 1.0 / ((1.0 - nu_tip**2) / E_tip + (1.0 - nu_sample**2) / E_sample)


def hertz_coefficient(E_star, R):
    """(4/3) E* sqrt(R): the Hertz force is this times indentation^1.5."""
    return (4.0 / 3.0) * E_star * jnp.sqrt(R)


def interaction_force(l, *, hr6, a0, hertz, model: str = "dmt"):
    """Tip-sample force at distance ``l``.

    ``hr6`` = H R / 6, ``a0`` intermolecular distance, ``hertz`` = (4/3) E* sqrt(R).
    dmt: -hr6/l^2 for l > a0, -hr6/a0^2 + hertz (a0 - l)^1.5 for l <= a0.
    hertz: no adhesion, hertz (a0 - l)^1.5 for l <= a0. vdw: sphere-flat attraction
    -hr6/l^2 saturated at l = a0 (no repulsion).
    """
    apart = l > a0
    l_safe = jnp.where(apart, l, a0)
    attraction = -hr6 / l_safe**2  # equals the saturated -hr6/a0^2 when in contact
    depth = jnp.where(apart, 0.0, a0 - l)
    depth_safe = jnp.where(depth > 0, depth, 1.0)
    repulsion = jnp.where(depth > 0, hertz * depth_safe * jnp.sqrt(depth_safe), 0.0)
    if model == "dmt":
        return attraction + repulsion
    if model == "hertz":
        return repulsion
    if model == "vdw":
        return attraction
    raise ValueError(f"unknown force model {model!r}")


def contact_damping(l, *, a0, visc, model: str = "dmt"):
    """The Kelvin-Voigt contact's damping coefficient at distance ``l``: ``visc`` sqrt(a0 - l)
    inside contact (``visc`` = eta sqrt(R)), 0 outside and for the 'vdw' law (no contact). The
    viscous force is minus this times dl/dt: it opposes both approach and retraction, so the
    contact dissipates eta sqrt(R (a0 - l)) (dl/dt)^2."""
    if model not in FORCE_MODELS:
        raise ValueError(f"unknown force model {model!r}")
    if model == "vdw":
        return jnp.zeros_like(l)
    depth = jnp.where(l > a0, 0.0, a0 - l)
    depth_safe = jnp.where(depth > 0, depth, 1.0)
    return jnp.where(depth > 0, visc * jnp.sqrt(depth_safe), 0.0)
