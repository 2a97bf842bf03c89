"""Scan carries that start batched where their scan's body will batch them.

Under `jax.vmap` a `lax.scan` whose initial carry holds an unbatched value (a sum starting from
zero) that its body makes batched (the sum of batched states) is batched twice: vmap's scan rule
batches the body, finds the carry's batching changed, and batches the body again. Nested scans
repeat that at every level, each pass of a level re-batching every scan inside it: the
closed-loop raster nests five, and the default tune's objective took 68 scan batchings and
about 5 s to trace (25 and 2.5-3 s with its carries started batched, `experiments/bench_compile.py`).
`batched_like` makes such a start batched exactly where a reference is, so every level settles
in one pass; the values, and so the numbers computed, are unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["batched_like"]


def batched_like(tree, ref):
    """``tree`` (a pytree of arrays), each leaf's value as it is, batched under `jax.vmap`
    wherever ``ref`` (an array or a pytree of them: its first leaf) is. A select with a constant
    true predicate: no arithmetic reaches the values, so a non-finite ``ref`` changes nothing."""
    anchor = jnp.ravel(jnp.asarray(jax.tree.leaves(ref)[0]))[0]

    def one(leaf):
        leaf = jnp.asarray(leaf)
        return jnp.where(True, leaf, anchor.astype(leaf.dtype))

    return jax.tree.map(one, tree)
