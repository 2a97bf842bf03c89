"""The ``afmjax`` console script: the simulator's commands (`afmjax.cli`) and the tuning ones,
``afmjax tune`` and ``afmjax sweep``, on the same plumbing (`afmjax.cli.app`).

Bad input: one line naming the parameter, exit 2; results already computed (sweep chunks, the
tune's per-method results printed so far) are kept.
"""

from __future__ import annotations

import afmjax.cli
from afmjax.cli import app

from ..compare import METHODS
from . import sweep, tune

__all__ = ["COMMANDS", "METHODS", "build_parser", "main", "entry"]

COMMANDS = (*afmjax.cli.COMMANDS, tune.COMMAND, sweep.COMMAND)


def build_parser():
    """The ``afmjax`` parser with every command, the tuning ones included."""
    return app.build_parser(COMMANDS)


def main(argv=None) -> int:
    """Run ``afmjax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    return app.main(argv, COMMANDS)


def entry() -> None:
    """The ``afmjax`` console script (`afmjax.cli.app.entry` with every command)."""
    app.entry(COMMANDS)
