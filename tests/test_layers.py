"""The encoder's max-pool against XLA's reduce_window: values bit-identical, gradients to the first maximum."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax.models.layers import max_pool_3x3_s2


def reference_max_pool(x):
    return jax.lax.reduce_window(
        x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0))
    )


@pytest.mark.parametrize("shape", [(2, 8, 12, 3), (1, 7, 9, 2), (2, 16, 20, 4)])
@pytest.mark.parametrize("kind", ["normal", "ties", "relu"])
def test_max_pool_matches_reduce_window(shape, kind):
    rng = np.random.default_rng(0)
    x = rng.standard_normal(shape).astype(np.float32)
    if kind == "ties":  # many equal maxima: the gradient must go to the first one only
        x = np.round(x)
    if kind == "relu":  # post-ReLU zeros, the encoder's real input
        x = np.maximum(x, 0.0)
    expected = reference_max_pool(x)
    pooled, vjp = jax.vjp(jax.jit(max_pool_3x3_s2), x)
    np.testing.assert_array_equal(pooled, expected)
    cotangent = rng.standard_normal(expected.shape).astype(np.float32)
    grad = vjp(cotangent)[0]
    grad_reference = jax.vjp(reference_max_pool, x)[1](cotangent)[0]
    np.testing.assert_allclose(grad, grad_reference, atol=1e-6, rtol=0)
    # Each window sends its cotangent to exactly one input: the totals agree.
    np.testing.assert_allclose(np.sum(grad), np.sum(cotangent), rtol=1e-5)
