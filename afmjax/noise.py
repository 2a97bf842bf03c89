"""Random draws for the thermal force and the detector noise: counter-based, one stream per key.

Each trajectory has its own key. Block j of ``block`` steps (steps j*block to (j+1)*block - 1)
draws its standard normals from ``fold_in(stream, j)``, so a step's draw is fixed by the key and
the step's index alone: the full and the loop-only observation of one run see the same noise,
a vmapped batch of keys gives independent streams, and gradients with the key held fixed are
those of one fixed noise history (common random numbers). Generated per block outside the step
loop, the draws cost a vectorised pass instead of a hash inside every step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["split", "draws"]


def split(key):
    """(stream key, initial-state key) of a trajectory's ``key`` (a typed or a raw uint32 key)."""
    stream, init = jax.random.split(key)
    return stream, init


def draws(stream, n0, length: int, block: int, width: int, dtype, hold: int = 1):
    """Normal draws, shape (``length``, ``width``), for the steps from ``n0`` (a multiple of
    ``block``, may be traced) on: one every ``hold`` steps (a divisor of ``block``), held, of
    variance 1 / ``hold`` (the density of a standard normal per step, `afmjax.run.choose_noise_hold`);
    ``hold`` 1 gives a standard normal per step."""
    if hold < 1 or block % hold:
        raise ValueError(f"hold {hold} must divide the block of {block} steps")
    n_blocks = -(-length // block)
    first = n0 // block
    keys = jax.vmap(lambda j: jax.random.fold_in(stream, j))(first + jnp.arange(n_blocks, dtype=jnp.asarray(n0).dtype))
    out = jax.vmap(lambda k: jax.random.normal(k, (block // hold, width), dtype))(keys)
    if hold > 1:
        out = jnp.broadcast_to(out[:, :, None, :] * (1.0 / hold) ** 0.5, (n_blocks, block // hold, hold, width))
    return out.reshape(n_blocks * block, width)[:length]
