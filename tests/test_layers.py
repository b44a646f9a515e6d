"""The encoder's max-pool against XLA's reduce_window (values bit-identical, gradients to the
first maximum); hrjax's BatchNorm against flax's (values, gradients, statistics, memory)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flax import nnx

from hrjax.models.layers import BN_EPSILON, BN_MOMENTUM, BatchNorm, max_pool_3x3_s2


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


def _batch_norms(features: int, axis_name=None):
    """hrjax's BatchNorm and flax's with the same constants and random scale, bias and statistics."""
    ours = BatchNorm(features, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, axis_name=axis_name, rngs=nnx.Rngs(0))
    theirs = nnx.BatchNorm(features, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, axis_name=axis_name,
                           rngs=nnx.Rngs(0))
    for bn in (ours, theirs):
        rng = np.random.default_rng(1)  # the same values in both
        bn.scale[...] = jnp.asarray(rng.uniform(0.5, 2.0, features), jnp.float32)
        bn.bias[...] = jnp.asarray(rng.standard_normal(features), jnp.float32)
        bn.mean[...] = jnp.asarray(rng.standard_normal(features), jnp.float32)
        bn.var[...] = jnp.asarray(rng.uniform(0.5, 2.0, features), jnp.float32)
    return ours, theirs


def _apply(bn, x, train: bool):
    """(output, d sum(output * w) / d (x, scale, bias), running mean, running var), jitted."""
    graphdef, state = nnx.split(bn)
    w = jnp.cos(jnp.arange(x.size, dtype=x.dtype).reshape(x.shape))

    @jax.jit
    def run(state, x):
        def loss(x, state):
            model = nnx.merge(graphdef, state)
            model.train()
            if not train:
                model.eval()
            y = model(x)
            return jnp.sum(y * w), (y, nnx.state(model, nnx.BatchStat))

        (_, (y, stats)), (dx, dparams) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(x, state)
        return y, dx, dparams, stats

    y, dx, dparams, stats = run(state, x)
    return y, dx, dparams["scale"][...], dparams["bias"][...], stats["mean"][...], stats["var"][...]


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("shape", [(2, 5, 7, 3), (3, 4, 6, 8)])
def test_batch_norm_matches_flax(train, shape):
    ours, theirs = _batch_norms(shape[-1])
    x = jnp.asarray(np.random.default_rng(2).normal(0.7, 2.0, shape), jnp.float32)
    got, expected = _apply(ours, x, train), _apply(theirs, x, train)
    names = ("output", "d/dx", "d/dscale", "d/dbias", "running mean", "running var")
    for name, a, b in zip(names, got, expected, strict=True):
        # Same operations in the same order: equal up to XLA fusing them differently.
        np.testing.assert_allclose(a, b, rtol=2e-6, atol=2e-6, err_msg=name)
    if train:  # the running statistics moved towards the batch's
        assert not np.allclose(got[4], ours.mean[...])


def test_batch_norm_synchronised_statistics_match_flax():
    """With axis_name, statistics are averaged over the axis (vmap stands in for devices)."""
    ours, theirs = _batch_norms(4, axis_name="d")
    x = jnp.asarray(np.random.default_rng(3).normal(-1.0, 3.0, (3, 2, 5, 6, 4)), jnp.float32)

    def under_vmap(bn):
        graphdef, state = nnx.split(bn)

        def one(state, x):
            model = nnx.merge(graphdef, state)
            model.train()
            return model(x), nnx.state(model, nnx.BatchStat)["mean"][...]

        return jax.jit(jax.vmap(one, in_axes=(None, 0), axis_name="d"))(state, x)

    (y, mean), (y_ref, mean_ref) = under_vmap(ours), under_vmap(theirs)
    np.testing.assert_allclose(y, y_ref, rtol=2e-6, atol=2e-6)
    np.testing.assert_allclose(mean, mean_ref, rtol=2e-6, atol=2e-6)
    np.testing.assert_allclose(mean[0], mean[2], rtol=0, atol=0)  # one statistic for all members


def test_batch_norm_backward_keeps_less_memory_than_flax():
    """The point of hrjax's BatchNorm: in conv -> BN -> ReLU chains the backward pass holds
    no second activation-sized buffer per layer (XLA's own accounting of the compiled grad)."""
    depth, shape = 6, (4, 32, 32, 16)
    kernels = [jnp.full((3, 3, 16, 16), 0.01 * (i + 1), jnp.float32) for i in range(depth)]

    def temp_bytes(make):
        norms = [make() for _ in range(depth)]
        graphdefs, states = zip(*(nnx.split(bn) for bn in norms), strict=True)

        def loss(x, kernels, states):
            for graphdef, state, k in zip(graphdefs, states, kernels, strict=True):
                bn = nnx.merge(graphdef, state, copy=True)
                bn.train()
                x = jax.nn.relu(bn(jax.lax.conv_general_dilated(
                    x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))))
            return jnp.sum(x)

        x = jnp.ones(shape, jnp.float32)
        compiled = jax.jit(jax.grad(loss, argnums=1)).lower(x, kernels, states).compile()
        return compiled.memory_analysis().temp_size_in_bytes

    activation = int(np.prod(shape)) * 4
    ours = temp_bytes(lambda: _batch_norms(16)[0])
    theirs = temp_bytes(lambda: _batch_norms(16)[1])
    assert ours <= theirs - (depth - 2) * activation, (ours, theirs, activation)
