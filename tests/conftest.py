"""Test session setup: float64 available (float32 runs stay float32: every array is cast)."""

import jax

jax.config.update("jax_enable_x64", True)
