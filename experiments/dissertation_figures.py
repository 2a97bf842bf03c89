"""Regenerate the dissertation's Figures 4.1-4.11 (each next to its instrument-like twin).

    python experiments/dissertation_figures.py [OUT_DIR]      (default results/dissertation)

The same as ``afmjax reproduce --out OUT_DIR``; the experiments live in `afmjax.reproduce`.
"""

import sys

import afmjax
from afmjax.cli import main

afmjax.configure_xla()  # its XLA options, before the first JAX computation

if __name__ == "__main__":
    out = sys.argv[1] if len(sys.argv) > 1 else "results/dissertation"
    sys.exit(main(["reproduce", "--out", out]))
