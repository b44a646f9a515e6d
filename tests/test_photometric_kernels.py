"""The C++ CPU kernels of the photometric error (L1 + 3x3 SSIM) against the pure-JAX error.

On CPU ``photometric_error`` calls the kernels by default, so test_losses.py checks them against
its references too; here both implementations are compared on the same inputs in float64:
values and the cotangents of both images, at the kinks (a == b, identical windows where the
clip sits exactly at 0), at the reflected borders of the smallest images, under vmap with a
shared image, and what the compiled program calls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from hrjax import kernels
from hrjax.losses import photometric_error

pytestmark = pytest.mark.skipif(
    kernels.compiler() is None, reason="no C++ compiler: the kernels cannot be built"
)


def error_and_grads(a, b, cotangent, implementation, l1_weight=0.15):
    def f(a, b):
        return photometric_error(a, b, l1_weight, implementation=implementation)

    value, vjp = jax.jit(lambda a, b: jax.vjp(f, a, b))(a, b)
    return (value, *vjp(cotangent))


@pytest.mark.parametrize("shape", [(9, 11, 3), (2, 2, 1), (2, 5, 4, 2), (3, 7, 2, 3)])
@pytest.mark.parametrize("l1_weight", [0.15, 0.0, 1.0])
def test_values_and_both_gradients_agree_float64(shape, l1_weight):
    with jax.enable_x64(True):
        rng = np.random.default_rng(sum(shape))
        a = rng.random(shape)
        b = rng.random(shape)
        b[..., 0, 1, :] = a[..., 0, 1, :]  # |a - b| at its kink
        cotangent = rng.standard_normal(shape[:-1])
        got = error_and_grads(a, b, cotangent, "cpu_kernels", l1_weight)
        expected = error_and_grads(a, b, cotangent, "xla", l1_weight)
        for name, x, y in zip(("error", "d/da", "d/db"), got, expected, strict=True):
            assert x.dtype == np.float64
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13, err_msg=name)


def test_identical_images_put_the_clip_at_its_bound():
    """a == b: SSIM is exactly 1, the dissimilarity exactly 0; JAX halves the gradient there."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(4)
        a = rng.random((6, 8, 3))
        cotangent = rng.standard_normal((6, 8))
        got = error_and_grads(a, a.copy(), cotangent, "cpu_kernels")
        expected = error_and_grads(a, a.copy(), cotangent, "xla")
        np.testing.assert_array_equal(got[0], np.zeros((6, 8)))
        for x, y in zip(got, expected, strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)


def test_check_grads_through_the_kernels_float64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(5)
        a, b = rng.random((2, 5, 6, 3)), rng.random((2, 5, 6, 3))
        check_grads(lambda a, b: photometric_error(a, b, implementation="cpu_kernels"), (a, b),
                    order=1, modes=("rev",), eps=1e-6)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_vmap_with_a_shared_image(dtype):
    """The objective's pattern: many warped images against one target (b unbatched)."""
    with jax.enable_x64(dtype == np.float64):
        rng = np.random.default_rng(6)
        warped = rng.random((3, 4, 8, 10, 3)).astype(dtype)
        target = rng.random((8, 10, 3)).astype(dtype)
        cotangent = rng.standard_normal((3, 4, 8, 10)).astype(dtype)

        def run(implementation):
            def f(a, b):
                one = lambda a: photometric_error(a, b, implementation=implementation)  # noqa: E731
                return jax.vmap(jax.vmap(one))(a)

            value, vjp = jax.jit(lambda a, b: jax.vjp(f, a, b))(warped, target)
            return (value, *vjp(cotangent))

        for x, y in zip(run("cpu_kernels"), run("xla"), strict=True):
            assert x.dtype == dtype and x.shape == y.shape
            if dtype == np.float64:
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)
            else:  # the variances E[aa] - mu^2 cancel; the two sum in different orders
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-4 * float(np.abs(y).max()))


def test_the_compiled_program_calls_the_kernels_and_drops_unused_gradients():
    a = jnp.ones((2, 6, 7, 3), jnp.float32)
    b = jnp.zeros((2, 6, 7, 3), jnp.float32)

    def grad_of_a(implementation):
        loss = lambda a: photometric_error(a, b, implementation=implementation).sum()  # noqa: E731
        return jax.jit(jax.value_and_grad(loss)).lower(a).compile().as_text()

    text = grad_of_a("cpu_kernels")
    assert 'custom_call_target="hrjax_photometric_error_f32"' in text
    assert text.count('custom_call_target="hrjax_photometric_error_grad_f32"') == 1  # not b's
    assert "hrjax_photometric" not in grad_of_a("xla")
