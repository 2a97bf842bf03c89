"""Progress bars for long work: one `tqdm` bar on stderr, so that stdout keeps only results.

`bar(total, desc=..., unit=..., quiet=...)` returns a tqdm bar (a disabled one with ``quiet``);
every long command and library loop that takes ``progress`` accepts True/False or such a bar.
Inside `tracking(bar)`, runs made with ``make_run(..., progress=True)`` move that bar as their
chunks finish (a host callback from the compiled scan, `report_steps`).
"""

from __future__ import annotations

import contextlib
import sys

import numpy as np
from tqdm.auto import tqdm

__all__ = ["bar", "tracking", "report_steps"]


def bar(total: int | None, *, desc: str, unit: str = "it", quiet: bool = False, initial: int = 0) -> tqdm:
    """A progress bar over ``total`` units of work (``initial`` already done, as when a run resumes)
    with rate and time estimate on stderr; a no-op bar when ``quiet``."""
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        file=sys.stderr,
        disable=quiet,
        dynamic_ncols=True,
        leave=True,
        mininterval=0.5,
    )


_BARS = []  # the bar that runs made with progress=True report to (the innermost `tracking`)


def report_steps(steps):
    """Move the innermost `tracking` bar to ``steps`` done (called from the compiled scan)."""
    if _BARS:
        bar = _BARS[-1]
        done = min(int(np.max(np.asarray(steps))), bar.total or 0)
        if bar.n == 0:
            bar.reset(bar.total)  # the clock starts with the first chunk, after compiling
        if done > bar.n:
            bar.update(done - bar.n)


@contextlib.contextmanager
def tracking(bar):
    """Inside, runs made with ``progress=True`` move ``bar`` (a tqdm bar over steps) as they go."""
    _BARS.append(bar)
    try:
        yield bar
    finally:
        _BARS.remove(bar)
