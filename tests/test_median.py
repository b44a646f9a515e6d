"""hrjax.median against NumPy's and jnp.median, bit for bit, on float32 and float64 rows."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax.median import kth_smallest, median


def rows(rng, dtype, n):
    """Rows of different character: positive depths, mixed signs with zeros of both signs, ties,
    a constant row and values spanning many binades."""
    depth = rng.uniform(0.1, 80.0, n)
    mixed = rng.normal(0.0, 3.0, n)
    mixed[: n // 4] = 0.0
    mixed[n // 4 : n // 3] = -0.0
    ties = rng.integers(0, 4, n).astype(np.float64)
    constant = np.full(n, 2.5)
    wide = np.exp(rng.uniform(-30, 30, n)) * rng.choice([-1.0, 1.0], n)
    return np.stack([depth, mixed, ties, constant, wide]).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [1, 2, 7, 64, 1001])
def test_median_equals_jnp_median_bit_for_bit(dtype, n):
    x = rows(np.random.default_rng(n), dtype, n)
    with jax.enable_x64(dtype == np.float64):
        got = np.asarray(jax.jit(median)(x))
        want = np.asarray(jnp.median(x, axis=-1))
        assert got.dtype == dtype
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(got, np.median(x.astype(np.float64), axis=-1), rtol=np.finfo(dtype).eps)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_every_order_statistic_is_the_sorted_value(dtype):
    x = rows(np.random.default_rng(1), dtype, 33)
    ks = np.arange(33)
    with jax.enable_x64(dtype == np.float64):
        got = np.asarray(jax.jit(kth_smallest)(x, ks))
    np.testing.assert_array_equal(got, np.sort(x, axis=-1))


def test_batched_shapes_vmap_and_no_gradient():
    rng = np.random.default_rng(2)
    x = rng.uniform(0.5, 20.0, (3, 4, 50)).astype(np.float32)
    np.testing.assert_array_equal(median(x), jnp.median(x, axis=-1))
    np.testing.assert_array_equal(jax.vmap(median)(x), jnp.median(x, axis=-1))
    grad = jax.grad(lambda x: median(x).sum())(x)
    assert float(jnp.abs(grad).max()) == 0.0
    with pytest.raises(TypeError, match="float32 or float64"):
        median(x.astype(jnp.bfloat16))
