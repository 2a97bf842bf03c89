"""A persistent cache of compiled programs for the ``afmjax`` command, shared between its runs.

JAX compiles every new program shape, and a tuning or imaging command compiles many (the default
``afmjax tune`` about 140 programs, a good part of its first run). JAX can keep compiled
programs on disk, keyed by the program, the JAX version and the flags, so a later run of the
same command loads them instead. The console
script turns that on in a folder of the user's cache; ``AFMJAX_COMPILE_CACHE`` names another
folder, or 'off' for none, and a ``JAX_COMPILATION_CACHE_DIR`` set by the user is left as it is.
"""

from __future__ import annotations

import os

import jax

__all__ = ["compile_cache_dir", "use_compile_cache", "ENV"]

ENV = "AFMJAX_COMPILE_CACHE"
_OFF = ("", "0", "off", "no", "false")


def compile_cache_dir(environ=None) -> str | None:
    """The folder the console script keeps compiled programs in, from ``environ`` (default
    `os.environ`): ``AFMJAX_COMPILE_CACHE`` if set ('off', '0' or empty: None), else
    ``$XDG_CACHE_HOME/afmjax/jax`` (``~/.cache/afmjax/jax``); None where the user already set
    ``JAX_COMPILATION_CACHE_DIR`` (JAX then uses that one)."""
    env = os.environ if environ is None else environ
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    if ENV in env:
        value = env[ENV].strip()
        return None if value.lower() in _OFF else os.path.expanduser(value)
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "afmjax", "jax")


def use_compile_cache(environ=None) -> str | None:
    """Point JAX's persistent compilation cache at `compile_cache_dir` (before the first
    compilation); every program is kept, the small ones too (a tune compiles ~140 single
    operations at ~35 ms each). Returns the folder, or None where nothing was changed (also when
    the folder cannot be made: the command then just compiles)."""
    folder = compile_cache_dir(environ)
    if folder is None:
        return None
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
