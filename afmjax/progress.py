"""Progress bars for long work: one `tqdm` bar on stderr, so that stdout keeps only results.

`bar(total, desc=..., unit=..., quiet=...)` returns a tqdm bar (a disabled one with ``quiet``);
every long command and library loop that takes ``progress`` accepts True/False or such a bar.
"""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

__all__ = ["bar"]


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
