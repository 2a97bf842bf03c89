"""What produced a result: the command, every parameter after overrides, versions, machine.

Every JSON document and saved file the command line writes carries `provenance(...)` under the
key ``"provenance"``, so that a result can be rerun and compared across machines.
"""

from __future__ import annotations

import datetime
import os
import platform
import sys

__all__ = ["provenance", "versions", "machine", "stamp_png"]


def versions() -> dict:
    """Versions of afmjax, Python and the numerical packages it runs on."""
    import jax
    import jaxlib
    import numpy

    from . import __version__

    out = {
        "afmjax": __version__,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": numpy.__version__,
    }
    for name in ("optax", "matplotlib", "scipy"):
        module = sys.modules.get(name)
        if module is not None:
            out[name] = getattr(module, "__version__", "?")
    return out


def machine() -> dict:
    """The host and the JAX backend the run used."""
    import jax

    devices = jax.devices()
    return {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devices],
        "x64": bool(jax.config.jax_enable_x64),
    }


def provenance(*, argv=None, params=None, **settings) -> dict:
    """The record stored beside a result. ``argv``: the command line (default ``sys.argv``);
    ``params``: the `Params` after every override (stored SI, field by field); ``settings``:
    the run's other choices (time step, mode, controller, ...), stored as given."""
    from .params import params_to_dict

    out = {
        "command": ["afmjax", *(sys.argv[1:] if argv is None else list(argv))],
        "time_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "versions": versions(),
        "machine": machine(),
    }
    if params is not None:
        out["params"] = params_to_dict(params)
    if settings:
        out["settings"] = settings
    return out


def stamp_png(path: str, record: dict) -> None:
    """Store ``record`` as JSON in the PNG at ``path`` (a tEXt chunk keyed "afmjax provenance",
    which image viewers and ``PIL.Image.open(path).text`` show), so a saved plot says what made it."""
    import json
    import struct
    import zlib

    with open(path, "rb") as fh:
        data = fh.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return
    body = b"afmjax provenance\x00" + json.dumps(record, default=str).encode("latin-1", "replace")
    chunk = struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))
    end = 8 + 12 + struct.unpack(">I", data[8:12])[0]  # after the header chunk
    from .interrupt import write_atomic

    write_atomic(path, data[:end] + chunk + data[end:])
