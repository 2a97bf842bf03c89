"""What a run will cost before it starts: steps, memory and time, and a refusal of runs that cannot fit.

The command line calls `estimate` for every run it is about to start, prints it with
``--dry-run``, and `check` refuses (one line naming the flags to change) a run whose memory
exceeds what the machine has free. The time is a rough guide from rates measured on a 2-core
machine (docs/benchmarks.md); the memory counts the arrays the scan holds at once.
"""

from __future__ import annotations

import os
from typing import NamedTuple

from .errors import ParameterError
from .integrator import Layout
from .loop import loop_size
from .reductions import Acc
from .run import MAX_STEPS, Run

__all__ = ["Estimate", "estimate", "check", "available_memory", "MAX_STEPS"]

# per trajectory-step on the 2-core machine (docs/benchmarks.md), rounded up: one trajectory
# ~180 ns, a batch of 1024 over both cores ~21 ns (full observation, fixed base); the tuner's
# closed-loop runs (observe="loop") 17-20 ns over both cores at 216 runs and more, ~25 at 108
_NS_SINGLE = 200.0
_NS_BATCHED = 40.0
_NS_BATCHED_LOOP = 30.0


class Estimate(NamedTuple):
    """``steps`` per trajectory, ``trajectories`` run at once, ``memory_bytes`` held at once,
    ``seconds`` a rough wall time (compiling not included)."""

    steps: int
    trajectories: int
    memory_bytes: int
    seconds: float

    def describe(self) -> str:
        gib = self.memory_bytes / 2**30
        total = self.steps * self.trajectories
        return (
            f"{self.steps:,} steps x {self.trajectories} trajectories = {total:.3g} trajectory-steps, "
            f"~{gib:.3g} GiB, ~{self.seconds:.3g} s on 2 cores (plus compiling)"
        )

    def as_dict(self) -> dict:
        return {
            "steps": self.steps,
            "trajectories": self.trajectories,
            "memory_bytes": self.memory_bytes,
            "seconds": self.seconds,
        }


def estimate(
    run: Run, n_modes: int, n_tones: int, *, trajectories: int = 1, extra_bytes: int = 0, slowdown: float = 1.0
) -> Estimate:
    """Cost of ``trajectories`` runs of ``run`` at once for a cantilever of ``n_modes`` modes
    driven at ``n_tones`` tones; ``extra_bytes`` for what the caller keeps besides; ``slowdown``
    of the step against a short profile (a 1024-point image line: 3, measured)."""
    n_loop = loop_size(run.loop) if run.loop is not None else 0
    state = Layout(n_modes, n_tones, n_loop).size
    item = 8 if run.x64 else 4
    sums = Acc(n_modes, n_tones, run.loop is not None).n_sums
    records = max(1, run.n_steps // run.record_every)
    columns = 5 + 2 * n_tones
    # a chunk's emitted states, their predecessors, the impact records and, in full observation,
    # the window terms and their weights; the trace; the impact list
    per_chunk = run.chunk * (3 * state + 3 + n_modes + (2 * sums if run.observe == "full" else 0))
    per_traj = item * (per_chunk + records * columns + 3 * run.max_impacts + 2 * state)
    memory = int(trajectories * per_traj * 2 + extra_bytes)  # x2: XLA's temporaries beside the live arrays
    batched = _NS_BATCHED_LOOP if run.observe in ("loop", "image") else _NS_BATCHED
    rate = slowdown * (batched + (_NS_SINGLE - batched) / trajectories)  # dispatch shared by the batch
    return Estimate(int(run.n_steps), int(trajectories), memory, run.n_steps * trajectories * rate * 1e-9)


def available_memory() -> int:
    """Bytes the machine has free now (Linux ``MemAvailable``; else the physical memory)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check(est: Estimate, *, flags: str, what: str = "run") -> None:
    """Refuse ``est`` if it cannot fit: `ParameterError` naming ``flags`` (the ones to change)."""
    free = available_memory()
    if est.memory_bytes > 0.8 * free:
        raise ParameterError(
            flags,
            f"{est.memory_bytes / 2**30:.3g} GiB",
            f"a {what} that fits in memory ({free / 2**30:.3g} GiB free): {est.describe()}; change these flags",
        )
