"""Test session setup: afmjax's XLA options (`afmjax.configure_xla`, before the first JAX
computation: the bit-identities the tests check assume them; the command-line runs the tests
start inherit them through ``XLA_FLAGS``), float64 available (float32 runs stay float32: every
array is cast), and one persistent compilation cache for the session and the command-line runs
its tests start (they compile the same programs in many processes; a cached program is the one
compilation gives)."""

import os
import tempfile

import jax

import afmjax

afmjax.configure_xla()

jax.config.update("jax_enable_x64", True)
_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "afmjax-jax-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
