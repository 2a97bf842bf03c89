"""Kahan-compensated addition, shared by the integrator and the controller's integrals."""

__all__ = ["kahan_add"]


def kahan_add(x, dx, comp):
    """x + dx with Kahan compensation ``comp``; returns (sum, new compensation)."""
    d = dx - comp
    total = x + d
    return total, (total - x) - d
