"""Workarounds for JAX behaviour that the library's custom VJPs run into."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def jax_values(*arrays: jax.Array) -> tuple[jax.Array, ...]:
    """The operands of a ``custom_vjp`` call, copied into JAX values (free under ``jit``).

    ``jax.vmap`` over NumPy inputs carries them as raw NumPy arrays, and a ``custom_vjp`` call
    under ``jit`` then fails with "non-canonical constant of type ndarray" (jax 0.10). The copy
    makes them JAX values; it lowers to nothing.
    """
    return tuple(jnp.array(x, copy=True) for x in arrays)
