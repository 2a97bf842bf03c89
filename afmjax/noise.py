"""Random draws for the thermal force and the detector noise: counter-based, one stream per key.

Each trajectory has its own key, and each noise channel (a mode's thermal force, the detector's
read, its phase-shifted copy: `channels`) a stream of its own under it: draw j of channel c is
word c mod 2 of Threefry-2x32-20 (Salmon et al., SC'11, the generator under `jax.random`) of the
counter (j, c // 2) under the stream's key, made a standard normal by the inverse error
function. A step's draw is so fixed by the key, the channel and the step's index alone: the full
and the loop-only observation of one run see the same noise, a vmapped batch of keys gives
independent streams, a channel's stream does not depend on which other channels a run draws,
and gradients with the key held fixed are those of one fixed noise history (common random
numbers).

Why a generator of its own: the draws are made per record of steps, outside the step loop, as
one vectorised pass, where `jax.random.normal` cost 37 ns a draw on a CPU core under afmjax's
XLA options (`afmjax.xla_loops`: no AVX2, so JAX's lowering of Threefry runs on 128-bit
integers) and the same Threefry written here in plain 32-bit arithmetic, a counter per draw,
7.4 ns (`experiments/bench_step.py`, 2026-12-23); `threefry2x32` is checked word for word
against `jax.extend.random.threefry_2x32` in the tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["split", "draws", "at_step", "per_step", "channels", "threefry2x32", "key_words", "normals"]

_ROTATIONS = (13, 15, 26, 6, 17, 29, 16, 24)  # Threefry-2x32's, Salmon et al. Table 4
_PARITY = 0x1BD11BDA  # the key schedule's constant
# channel ids: mode i's thermal force is channel i; the detector's two far above any mode count,
# so that a run's thermal streams are the same with or without the detector's noise
DETECTOR_READ = 1 << 20
DETECTOR_QUADRATURE = DETECTOR_READ + 1


def split(key):
    """(stream key, initial-state key) of a trajectory's ``key`` (a typed or a raw uint32 key)."""
    stream, init = jax.random.split(key)
    return stream, init


def channels(n_modes: int, thermal: bool, detector: bool) -> tuple:
    """The channel ids a run draws, in the order its steps read them: the ``n_modes`` thermal
    forces (``thermal``), then the detector's read and its phase-shifted copy (``detector``)."""
    return tuple(range(n_modes)) * bool(thermal) + (DETECTOR_READ, DETECTOR_QUADRATURE) * bool(detector)


def _rotl(x, r: int):
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 with 20 rounds of the counter words (``x0``, ``x1``) under the key words
    (``k0``, ``k1``) (uint32, broadcast): the two output words."""
    ks = (k0, k1, k0 ^ k1 ^ np.uint32(_PARITY))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(20):
        x0 = x0 + x1
        x1 = _rotl(x1, _ROTATIONS[i % 8]) ^ x0
        if i % 4 == 3:  # key injection every four rounds
            s = i // 4 + 1
            x0 = x0 + ks[s % 3]
            x1 = x1 + ks[(s + 1) % 3] + np.uint32(s)
    return x0, x1


def key_words(key):
    """The two uint32 key words of a typed or raw key (a key of more words is folded to two)."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    words = jnp.asarray(key, jnp.uint32).reshape(-1)
    k0, k1 = words[0], words[1]
    for i in range(2, words.shape[0] - 1, 2):
        k0, k1 = threefry2x32(k0, k1, words[i], words[i + 1])
    return k0, k1


def normals(words, dtype):
    """Standard normals from uint32 ``words``: 23 bits each make a uniform on the odd multiples
    of 2^-23 in (-1, 1), exact and symmetric about 0, then sqrt(2) erfinv (the tails end at
    5.3 sigma, as float32 uniforms end them)."""
    m = (words >> np.uint32(9)).astype(jnp.int32)
    u = (2 * m + (1 - (1 << 23))).astype(dtype) * dtype(2.0**-23)
    return dtype(np.sqrt(2.0)) * jax.lax.erf_inv(u)


def draws(stream, n0, length: int, ids: tuple, dtype, hold: int = 1) -> tuple:
    """Normal draws for the ``length`` steps from ``n0`` (a multiple of ``hold``, may be traced) on,
    one array per channel of ``ids`` (`channels`) of one draw per ``hold`` steps (ceil(``length`` /
    ``hold``) draws, step n reading draw (n - ``n0``) // ``hold``: `at_step`), each of variance 1 /
    ``hold``, the density of a standard normal per step (`afmjax.run.choose_noise_hold`)."""
    if hold < 1:
        raise ValueError(f"hold {hold} must be >= 1")
    dtype = jnp.dtype(dtype).type
    k0, k1 = key_words(stream)
    n_draws = -(-length // hold)
    n0 = jnp.asarray(n0)
    j = (n0 // hold + jnp.arange(n_draws, dtype=n0.dtype)).astype(jnp.uint32)
    words = {}
    for pair in dict.fromkeys(c // 2 for c in ids):  # two channels share a counter, a word each
        words[2 * pair], words[2 * pair + 1] = threefry2x32(k0, k1, j, np.uint32(pair))
    scale = dtype((1.0 / hold) ** 0.5)
    return tuple(normals(words[c], dtype) * scale if hold > 1 else normals(words[c], dtype) for c in ids)


def at_step(z: tuple, local, hold: int) -> tuple:
    """The draws of `draws` that step ``local`` (counted from its ``n0``; an unbatched scalar, so
    that the look-up is a slice, not a gather) reads: held, the same over ``hold`` steps."""
    i = local // hold if hold > 1 else local
    return tuple(jax.lax.dynamic_index_in_dim(a, i, keepdims=False) for a in z)


def per_step(z: tuple, length: int, hold: int) -> tuple:
    """The draws of `draws` as one value per step, (``length``,) per channel (for vectorised use
    outside a step loop)."""
    return tuple(jnp.repeat(a, hold)[:length] if hold > 1 else a for a in z)
