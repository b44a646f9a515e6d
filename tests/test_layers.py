"""The encoder's max-pool against XLA's reduce_window (values bit-identical, gradients to the
first maximum); the stem convolution's space-to-depth input gradient against lax's stride-2
convolution (float64, numerical Jacobians); hrjax's BatchNorm against flax's (values, gradients,
statistics, memory)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.test_util import check_grads

from hrjax.models.layers import (
    BN_EPSILON,
    BN_MOMENTUM,
    CONV_PATCHES_ENV,
    BatchNorm,
    conv_general_dilated,
    decoder_conv,
    encoder_conv,
    max_pool_3x3_s2,
    patches_conv,
    space_to_depth_conv,
    stem_conv_general_dilated,
    use_patches,
)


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


NHWC_HWIO = ("NHWC", "HWIO", "NHWC")

# (H, W, kernel, padding): even and odd sizes, the 7x7 stem, even kernels, asymmetric padding,
# and paddings the outputs never read (lax.pad crops them).
STRIDE2_CASES = [(12, 16, 7, 3), (13, 11, 7, 3), (9, 10, 3, 1), (8, 8, 4, 0), (10, 9, 5, (2, 1)),
                 (7, 7, 1, 0), (6, 9, 2, (0, 1))]


def _stride2_case(h, w, kernel_size, padding, channels=3, out_features=5):
    rng = np.random.default_rng(h * 100 + w)
    x = rng.standard_normal((2, h, w, channels))
    kernel = rng.standard_normal((kernel_size, kernel_size, channels, out_features))
    pad = (padding, padding) if isinstance(padding, int) else padding
    return x, kernel, (pad, pad)


def _lax_stride2(x, kernel, padding):
    return jax.lax.conv_general_dilated(x, kernel, (2, 2), padding, dimension_numbers=NHWC_HWIO)


@pytest.mark.parametrize("case", STRIDE2_CASES)
def test_space_to_depth_conv_matches_stride2_conv(case):
    with jax.enable_x64(True):
        x, kernel, padding = _stride2_case(*case)
        expected = _lax_stride2(x, kernel, padding)
        got = jax.jit(space_to_depth_conv, static_argnums=2)(x, kernel, padding)
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def _stem(x, kernel, padding):
    numbers = jax.lax.conv_dimension_numbers(x.shape, kernel.shape, NHWC_HWIO)
    return stem_conv_general_dilated(x, kernel, (2, 2), padding, dimension_numbers=numbers)


@pytest.mark.parametrize("case", STRIDE2_CASES)
def test_stem_conv_values_and_gradients_match_lax(case):
    with jax.enable_x64(True):
        x, kernel, padding = _stride2_case(*case)
        cotangent = np.random.default_rng(1).standard_normal(_lax_stride2(x, kernel, padding).shape)
        value, vjp = jax.vjp(jax.jit(lambda x, k: _stem(x, k, padding)), x, kernel)
        expected, expected_vjp = jax.vjp(lambda x, k: _lax_stride2(x, k, padding), x, kernel)
        np.testing.assert_array_equal(value, expected)  # the forward pass is lax's own
        x_grad, kernel_grad = vjp(cotangent)
        expected_x_grad, expected_kernel_grad = expected_vjp(cotangent)
        np.testing.assert_allclose(x_grad, expected_x_grad, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(kernel_grad, expected_kernel_grad)


def test_stem_conv_gradients_match_numerical_jacobians():
    with jax.enable_x64(True):
        x, kernel, padding = _stride2_case(11, 10, 7, 3, channels=2, out_features=3)
        check_grads(lambda x, k: _stem(x, k, padding), (x, kernel), order=2, modes=["rev"],
                    atol=1e-6, rtol=1e-6)


def test_stem_conv_passes_other_convolutions_to_lax():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 9, 9, 2)).astype(np.float32)
    kernel = rng.standard_normal((3, 3, 2, 4)).astype(np.float32)
    numbers = jax.lax.conv_dimension_numbers(x.shape, kernel.shape, NHWC_HWIO)
    for strides, padding, dilation in (((1, 1), ((1, 1), (1, 1)), None), ((2, 2), "SAME", None),
                                       ((2, 2), ((1, 1), (1, 1)), (2, 2))):
        got = stem_conv_general_dilated(x, kernel, strides, padding, rhs_dilation=dilation,
                                        dimension_numbers=numbers)
        expected = jax.lax.conv_general_dilated(x, kernel, strides, padding, rhs_dilation=dilation,
                                                dimension_numbers=numbers)
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("platform, lhs_dilation", [("cpu", "[1, 1]"), ("cuda", "[2, 2]"), ("tpu", "[2, 2]")])
def test_stem_input_gradient_form_per_platform(platform, lhs_dilation):
    """CPU takes the block form (no zero-dilated cotangent); GPU and TPU keep lax's direct form."""
    x, kernel = jnp.ones((2, 32, 48, 6)), jnp.ones((7, 7, 6, 8))
    input_grad = jax.grad(lambda x: jnp.sum(_stem(x, kernel, ((3, 3), (3, 3)))))
    text = jax.jit(input_grad).trace(x).lower(lowering_platforms=(platform,)).as_text()
    assert text.count("stablehlo.convolution") == 1
    assert f"lhs_dilate = {lhs_dilation}" in text


def test_encoder_stem_input_gradient_matches_plain_conv():
    """The nnx.Conv of the encoders' stem: same output and input gradient as with lax's conv."""
    stem = encoder_conv(6, 8, 7, 2, 3, rngs=nnx.Rngs(0), conv_general_dilated=stem_conv_general_dilated)
    plain = encoder_conv(6, 8, 7, 2, 3, rngs=nnx.Rngs(0))
    x = np.random.default_rng(2).standard_normal((2, 32, 48, 6)).astype(np.float32)
    np.testing.assert_array_equal(stem(x), plain(x))
    grad = jax.jit(jax.grad(lambda x: jnp.sum(jnp.tanh(stem(x)))))(x)
    expected = jax.grad(lambda x: jnp.sum(jnp.tanh(plain(x))))(x)
    np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-5)


# (H, W, kernel, strides, padding): the networks' deepest features (padded input no larger
# than the kernel), stride 2, odd sizes, 1x1 kernels, non-square kernels, asymmetric and
# cropping (negative) paddings, larger inputs.
PATCHES_CASES = [(2, 3, (3, 3), (1, 1), ((1, 1), (1, 1))), (1, 1, (3, 3), (1, 1), ((1, 1), (1, 1))),
                 (4, 6, (3, 3), (2, 2), ((1, 1), (1, 1))), (3, 5, (3, 3), (2, 2), ((1, 1), (1, 1))),
                 (2, 3, (1, 1), (1, 1), ((0, 0), (0, 0))), (5, 7, (1, 1), (2, 2), ((0, 0), (0, 0))),
                 (7, 9, (3, 2), (2, 1), ((2, 0), (0, 1))), (6, 5, (2, 3), (1, 2), ((0, 1), (2, 1))),
                 (9, 8, (3, 3), (1, 1), ((-1, 1), (1, 0))), (12, 13, (5, 5), (1, 1), ((2, 2), (2, 2)))]


def _patches_case(h, w, kernel_hw, channels=3, out_features=4):
    rng = np.random.default_rng(h * 100 + w + kernel_hw[0])
    x = rng.standard_normal((2, h, w, channels))
    kernel = rng.standard_normal((*kernel_hw, channels, out_features))
    return x, kernel


def _lax_conv(x, kernel, strides, padding):
    return jax.lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=NHWC_HWIO)


def _hrjax_conv(x, kernel, strides, padding):
    numbers = jax.lax.conv_dimension_numbers(x.shape, kernel.shape, NHWC_HWIO)
    return conv_general_dilated(x, kernel, strides, padding, dimension_numbers=numbers)


@pytest.mark.parametrize("conv", [patches_conv, _hrjax_conv], ids=["patches_conv", "conv_general_dilated"])
@pytest.mark.parametrize("case", PATCHES_CASES)
def test_patches_conv_values_and_gradients_match_lax(case, conv):
    h, w, kernel_hw, strides, padding = case
    with jax.enable_x64(True):
        x, kernel = _patches_case(h, w, kernel_hw)
        expected, expected_vjp = jax.vjp(lambda x, k: _lax_conv(x, k, strides, padding), x, kernel)
        value, vjp = jax.vjp(jax.jit(lambda x, k: conv(x, k, strides, padding)), x, kernel)
        assert value.shape == expected.shape and value.dtype == jnp.float64
        np.testing.assert_allclose(value, expected, rtol=0, atol=1e-12)
        cotangent = np.random.default_rng(1).standard_normal(expected.shape)
        for got, want in zip(jax.jit(vjp)(cotangent), expected_vjp(cotangent)):
            assert got.shape == want.shape
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_conv_general_dilated_gradients_match_numerical_jacobians():
    with jax.enable_x64(True):
        x, kernel = _patches_case(3, 4, (3, 3), channels=2, out_features=3)
        padding = ((1, 1), (1, 1))
        assert use_patches(x.shape, kernel.shape, (1, 1), padding)
        check_grads(lambda x, k: _hrjax_conv(x, k, (1, 1), padding), (x, kernel), order=2, modes=["rev"],
                    atol=1e-6, rtol=1e-6)


def test_use_patches_picks_outputs_no_larger_than_the_kernel():
    pad1, pad0 = ((1, 1), (1, 1)), ((0, 0), (0, 0))
    assert use_patches((8, 2, 3, 512), (3, 3, 512, 512), (1, 1), pad1)  # ResNet18's layer4 at 64x96
    assert use_patches((8, 4, 6, 256), (3, 3, 256, 512), (2, 2), pad1)  # its stride-2 entry: 2x3 out
    assert use_patches((8, 1, 40, 64), (3, 3, 64, 64), (1, 1), pad1)  # short, however wide
    assert not use_patches((8, 3, 3, 8), (1, 1, 8, 8), (2, 2), pad0)  # 2x2 out of a 1x1 kernel: 2 > 1
    assert not use_patches((8, 4, 6, 256), (3, 3, 256, 256), (1, 1), pad1)  # layer3 at 64x96: 4x6 out
    assert not use_patches((8, 16, 52, 64), (3, 3, 64, 64), (1, 1), pad1)  # layer1 at 64x208


def test_conv_general_dilated_passes_other_convolutions_to_lax():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 2, 3, 2)).astype(np.float32)
    kernel = rng.standard_normal((3, 3, 2, 4)).astype(np.float32)
    numbers = jax.lax.conv_dimension_numbers(x.shape, kernel.shape, NHWC_HWIO)
    for padding, dilation, groups in (("SAME", None, 1), (((1, 1), (1, 1)), (2, 2), 1), (((1, 1), (1, 1)), None, 2)):
        k = kernel[:, :, :1] if groups == 2 else kernel
        text = jax.jit(lambda x, k: conv_general_dilated(
            x, k, (1, 1), padding, rhs_dilation=dilation, dimension_numbers=numbers,
            feature_group_count=groups)).trace(x, k).lower(lowering_platforms=("cpu",)).as_text()
        assert "stablehlo.convolution" in text
        got = conv_general_dilated(x, k, (1, 1), padding, rhs_dilation=dilation, dimension_numbers=numbers,
                                   feature_group_count=groups)
        expected = jax.lax.conv_general_dilated(x, k, (1, 1), padding, rhs_dilation=dilation,
                                                dimension_numbers=numbers, feature_group_count=groups)
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("platform, convolutions", [("cpu", 0), ("cuda", 3), ("tpu", 3)])
def test_small_conv_form_per_platform(platform, convolutions):
    """CPU runs a convolution on the deepest features, its value and both gradients, as matrix
    products; GPU and TPU keep lax's three convolutions."""
    x, kernel = jnp.ones((8, 2, 3, 16)), jnp.ones((3, 3, 16, 16))

    def loss(x, kernel):
        return jnp.sum(jnp.tanh(_hrjax_conv(x, kernel, (1, 1), ((1, 1), (1, 1)))))

    text = jax.jit(jax.grad(loss, argnums=(0, 1))).trace(x, kernel).lower(lowering_platforms=(platform,)).as_text()
    assert text.count("stablehlo.convolution") == convolutions
    assert ("stablehlo.dot_general" in text) == (platform == "cpu")


@pytest.mark.parametrize("shape, switch", [((2, 16, 20, 8), "1"), ((2, 2, 3, 8), "0")])
def test_conv_keeps_lax_on_cpu_for_large_inputs_or_when_switched_off(shape, switch, monkeypatch):
    monkeypatch.setenv(CONV_PATCHES_ENV, switch)
    x, kernel = jnp.ones(shape), jnp.ones((3, 3, 8, 8))
    text = jax.jit(lambda x: _hrjax_conv(x, kernel, (1, 1), ((1, 1), (1, 1)))).trace(x).lower(
        lowering_platforms=("cpu",)).as_text()
    assert text.count("stablehlo.convolution") == 1


@pytest.mark.parametrize("make", [
    lambda: encoder_conv(16, 8, 3, 2, 1, rngs=nnx.Rngs(0)),
    lambda: decoder_conv(16, 8, 3, 1, rngs=nnx.Rngs(0)),
], ids=["encoder_conv", "decoder_conv"])
def test_network_convs_use_patches_on_small_inputs(make):
    """encoder_conv and decoder_conv: lax's output and gradients on a (2, 3) feature map, with no
    convolution left in the CPU program."""
    conv, plain = make(), make()
    plain.conv_general_dilated = jax.lax.conv_general_dilated
    x = np.random.default_rng(3).standard_normal((4, 2, 3, 16)).astype(np.float32)

    def loss(module, x):
        return jnp.sum(jnp.tanh(module(x)))

    np.testing.assert_allclose(conv(x), plain(x), rtol=1e-5, atol=1e-5)
    grads = jax.jit(nnx.grad(loss, argnums=(0, 1)))(conv, x)
    expected = nnx.grad(loss, argnums=(0, 1))(plain, x)
    for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(expected)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    text = jax.jit(lambda x: loss(conv, x)).trace(x).lower(lowering_platforms=("cpu",)).as_text()
    assert "stablehlo.convolution" not in text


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
