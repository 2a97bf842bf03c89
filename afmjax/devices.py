"""Batches spread over the host's devices: one CPU device per core, each running its share.

XLA's CPU runtime runs one computation's step loop on one core (a batched step is a few dozen
small kernels, too small to split). Declaring one CPU device per core (`use_host_cores`, before
JAX starts its backend) and splitting a batch over them (`spread_vmap`) runs the shares side by
side, with one device's results up to float32 rounding. The command line does this; a library
user calls `use_host_cores` first thing.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["host_cores", "use_host_cores", "spread_vmap", "spread_batch", "lane_vmap", "lanes", "VECTOR_BYTES"]

# the vector width XLA's CPU backend emits: AVX's 256 bits (afmjax caps x86-64 at AVX,
# `afmjax.xla_loops`; XLA prefers 256-bit vectors on AVX-512 hosts too); a multiple of NEON's 128
VECTOR_BYTES = 32


def host_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def use_host_cores(n: int | None = None) -> int:
    """Make JAX's CPU backend one device per core (``n``: how many; default `host_cores`).

    Only before JAX has started its backend (the first computation): afterwards the device
    count is fixed and this returns the devices there are. Returns the number of devices."""
    from .xla_loops import backend_started

    if backend_started():
        return len(jax.devices())
    n = host_cores() if n is None else int(n)
    if n > 1:
        jax.config.update("jax_num_cpu_devices", n)
    return len(jax.devices())


def lanes(dtype) -> int:
    """Trajectories per vector of ``dtype`` (8 for float32, 4 for float64)."""
    return max(1, VECTOR_BYTES // np.dtype(dtype).itemsize)


def _lane_multiple(size: int, width: int) -> int:
    """``size`` rounded up to whole vectors of ``width``, where it exceeds one vector (a batch of
    a few trajectories ran fastest as it was: 3 runs 1.9 us a step, padded to 8 3.2 us)."""
    return size if size <= width else -(-size // width) * width


def _pad_rows(args, size: int, to: int):
    """Every leaf of ``args`` padded from ``size`` to ``to`` rows with copies of its last row."""
    if to == size:
        return args
    return jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], to - size, axis=0)]), args)


def _lanes_of(args) -> int:
    floats = [a for a in jax.tree.leaves(args) if jnp.issubdtype(jnp.result_type(a), jnp.floating)]
    return lanes(jnp.result_type(floats[0])) if floats else 1


def lane_vmap(fun):
    """``jax.vmap(fun)`` over the leading axis of every argument, the batch padded to whole
    vector lanes (`lanes` of its first floating argument) with copies of its last element and the
    padding dropped from the result: the same numbers as ``jax.vmap(fun)``, bit for bit."""
    batched = jax.vmap(fun)

    def call(*args):
        size = jax.tree.leaves(args)[0].shape[0]
        to = _lane_multiple(size, _lanes_of(args))
        if to == size:
            return batched(*args)
        return jax.tree.map(lambda a: a[:size], batched(*_pad_rows(args, size, to)))

    return call


def spread_vmap(fun, *, devices=None, lane_pad: bool = False):
    """``jax.vmap(fun)`` over the leading axis of every argument, the batch split evenly over
    ``devices`` (default all, `jax.devices()`; with `jax.shard_map`, the batch padded with copies
    of its last element to a multiple of the device count, the padding dropped from the result).
    Each device runs ``fun`` on its share as vmap would on one device. The results are those of
    the same batch on one device up to float32 rounding: a share's vector width can change it,
    and an impacting orbit can amplify that into another sample of its error history (judged
    means then agree within their standard errors, measured on 96 four-line runs). ``lane_pad``:
    each device's share also padded to whole vector lanes, as `lane_vmap` pads (for a batch of
    trajectories, the step's vector axis; not for a batch of points whose runs are batched inside)."""
    return _spread(jax.vmap(fun), devices=devices, lane_pad=lane_pad, alone=lane_vmap(fun) if lane_pad else None)


def spread_batch(fun, *, devices=None):
    """``fun``, a function of batches (the leading axis of every argument, rows independent),
    called on ``devices`` (default all) with each device's share of the rows, as `spread_vmap`
    splits a vmapped function's: for a function that batches its rows itself (e.g. with the rows
    as the inner axis of a nested vmap)."""
    return _spread(fun, devices=devices, lane_pad=False)


def _spread(batched, *, devices, lane_pad, alone=None):
    def call(*args):
        use = list(jax.devices() if devices is None else devices)
        n = len(use)
        if n < 2:
            return (alone or batched)(*args)
        size = jax.tree.leaves(args)[0].shape[0]
        share = -(-size // n)
        if lane_pad:
            share = _lane_multiple(share, _lanes_of(args))
        args = _pad_rows(args, size, share * n)
        mesh = jax.sharding.Mesh(np.asarray(use), ("batch",))
        rows = jax.sharding.PartitionSpec("batch")
        out = jax.shard_map(batched, mesh=mesh, in_specs=rows, out_specs=rows, check_vma=False)(*args)
        return jax.tree.map(lambda a: a[:size], out)

    return call
