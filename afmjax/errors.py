"""Errors raised at the public boundary."""

from __future__ import annotations

__all__ = ["ParameterError", "SimulationDiverged"]


class ParameterError(ValueError):
    """A user-supplied value is out of range.

    The message names the parameter, the value given and what is allowed; the CLI prints it
    on one line and exits with status 2.
    """

    def __init__(self, name: str, value, allowed: str):
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"invalid {name}={value!r}: {allowed}")


class SimulationDiverged(RuntimeError):
    """The integration left the finite range (NaN/inf or runaway deflection)."""

    def __init__(self, step: int, time_s: float):
        self.step = step
        self.time_s = time_s
        super().__init__(
            f"simulation diverged at step {step} (t = {time_s:.6g} s); "
            "reduce the time step (--dt-ns) or check the parameters"
        )
