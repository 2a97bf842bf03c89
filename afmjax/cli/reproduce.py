"""``afmjax reproduce``: the dissertation's Figures 4.1-4.11 regenerated into a folder.

A thin layer over `afmjax.reproduce.reproduce`.
"""

from __future__ import annotations

import json
import os

from ..errors import ParameterError
from . import common
from .app import Command


def add_arguments(p):
    """The flags of ``afmjax reproduce``."""
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--figures", help="comma list of figure names (default all: fig4_1 .. fig4_11)")
    p.add_argument("--json", action="store_true", help="print the figures' numbers as one JSON object")
    common.long_flags(p, dry_run=False)


def run(args) -> int:
    """Run ``afmjax reproduce`` on the parsed flags ``args``; returns the exit status."""
    import time

    from ..progress import bar
    from ..reproduce import FIGURES, reproduce

    names = None if args.figures is None else [n.strip() for n in args.figures.split(",") if n.strip()]
    if names is not None and (not names or any(n not in FIGURES for n in names)):
        raise ParameterError("--figures", args.figures, f"comma list of {', '.join(FIGURES)}")
    parent = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(parent):
        raise ParameterError("--out", args.out, f"a folder inside an existing one ({parent} does not exist)")
    t0 = time.perf_counter()
    todo = names or list(FIGURES)
    progress = bar(len(todo), desc="reproduce", unit="figure", quiet=args.quiet)
    numbers = reproduce(
        args.out, figures=names, progress=progress, provenance=common.provenance_of(args, None, figures=todo)
    )
    progress.close()
    if args.json:
        print(json.dumps({"out": args.out, "figures": numbers, "wall_s": time.perf_counter() - t0}))
    else:
        print(f"afmjax reproduce: {len(numbers)} figures in {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


COMMAND = Command("reproduce", "regenerate the dissertation's Figures 4.1-4.11 into a folder", add_arguments, run)
