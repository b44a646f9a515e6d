"""The median along the last axis by bisection on the values' bit patterns, without a sort.

``jnp.median`` sorts, XLA's CPU sort is slow (docs/performance.md has the numbers), and the train
step takes two per-example medians of the depth (the augmentation's scene scale and a
diagnostic). An order statistic needs no sort: the k-th smallest value is the smallest v with at
least k + 1 values <= v, and bisecting v over the integers that order the floats like their
values takes as many counting passes as the float has bits. The result equals ``jnp.median``'s
bit for bit (same two order statistics, same interpolation), so swapping one for the other does
not change training.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

_INT_OF = {jnp.dtype(jnp.float32): jnp.int32, jnp.dtype(jnp.float64): jnp.int64}


def _ordered_keys(x: jax.Array) -> jax.Array:
    """Integers with the order of the floats ``x``: the bits, with the negatives' magnitude flipped."""
    itype = _INT_OF[x.dtype]
    bits = jax.lax.bitcast_convert_type(x, itype)
    return jnp.where(bits < 0, bits ^ jnp.iinfo(itype).max, bits)


def _floats_of(keys: jax.Array, dtype) -> jax.Array:
    itype = keys.dtype
    bits = jnp.where(keys < 0, keys ^ jnp.iinfo(itype).max, keys)
    return jax.lax.bitcast_convert_type(bits, dtype)


def kth_smallest(x: ArrayLike, ks: ArrayLike) -> jax.Array:
    """(..., N) floats, (K,) 0-based ranks -> (..., K): the ks-th smallest of each row.

    Exact for float32 and float64 rows without NaN; no gradient (a stop_gradient is applied).
    """
    x = jax.lax.stop_gradient(jnp.asarray(x))
    if x.dtype not in _INT_OF:
        raise TypeError(f"kth_smallest takes float32 or float64, not {x.dtype}")
    keys = _ordered_keys(x)
    needed = jnp.asarray(ks, keys.dtype) + 1  # (K,): how many values must be <= the answer
    lo = jnp.broadcast_to(jnp.min(keys, axis=-1, keepdims=True), (*x.shape[:-1], needed.shape[0]))
    hi = jnp.broadcast_to(jnp.max(keys, axis=-1, keepdims=True), lo.shape)

    def halve(_, bounds):
        lo, hi = bounds
        mid = (lo >> 1) + (hi >> 1) + (lo & hi & 1)  # floor((lo + hi) / 2) without overflow
        count = jnp.sum(keys[..., None, :] <= mid[..., None], axis=-1, dtype=keys.dtype)
        enough = count >= needed
        return jnp.where(enough, lo, mid + 1), jnp.where(enough, mid, hi)

    lo, _ = jax.lax.fori_loop(0, 8 * x.dtype.itemsize, halve, (lo, hi))
    return _floats_of(lo, x.dtype)


def median(x: ArrayLike) -> jax.Array:
    """(..., N) -> (...): the median of each row, equal to ``jnp.median(x, axis=-1)``; no gradient."""
    x = jnp.asarray(x)
    n = x.shape[-1]
    lower, upper = jnp.moveaxis(kth_smallest(x, [(n - 1) // 2, n // 2]), -1, 0)
    half = jnp.asarray(0.5, x.dtype)
    return lower * half + upper * half
