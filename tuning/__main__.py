"""``python -m tuning tune|sweep ...``: the same as ``afmjax tune|sweep ...``."""

import sys

from .cli import entry

if __name__ == "__main__":
    sys.exit(entry())
