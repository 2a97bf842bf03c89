"""Scaled units used inside the scan.

SI is used at every public boundary. Inside the integrator lengths are in nm, times in us and
masses in 1e-12 kg, so forces come out in nN, energies in aJ, stiffness in N/m and moduli in
GPa: every state variable and intermediate is O(1e-3..1e3), which keeps float32 forward and
reverse passes accurate (SI-sized intermediates such as H R ~ 1e-28 underflow in float32).
"""

LENGTH = 1e-9  # m per internal length unit (nm)
TIME = 1e-6  # s per internal time unit (us)
MASS = 1e-12  # kg per internal mass unit
FORCE = MASS * LENGTH / TIME**2  # = 1e-9 N (nN)
ENERGY = FORCE * LENGTH  # = 1e-18 J (aJ)
STIFFNESS = FORCE / LENGTH  # = 1 N/m
PRESSURE = FORCE / LENGTH**2  # = 1e9 Pa (GPa)
VELOCITY = LENGTH / TIME  # = 1e-3 m/s
FREQUENCY = 1.0 / TIME  # = 1e6 1/s

__all__ = [
    "LENGTH",
    "TIME",
    "MASS",
    "FORCE",
    "ENERGY",
    "STIFFNESS",
    "PRESSURE",
    "VELOCITY",
    "FREQUENCY",
]
