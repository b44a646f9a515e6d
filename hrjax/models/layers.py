"""Building blocks shared by the encoder and the decoders (NHWC, PyTorch-equivalent init)."""

from __future__ import annotations

import functools
import math
import os

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import ArrayLike

from hrjax.kernels.dispatch import on_cpu

# BatchNorm as in torchvision: torch momentum 0.1 updates running = 0.9 running + 0.1 batch,
# which is flax momentum 0.9.
BN_MOMENTUM = 0.9
BN_EPSILON = 1e-5

# torchvision's ResNet init: kaiming_normal_(mode="fan_out", nonlinearity="relu").
_kaiming_normal_fan_out = jax.nn.initializers.variance_scaling(2.0, "fan_out", "normal")
# torch.nn.Conv2d's default: kaiming_uniform_(a=sqrt(5)), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
_torch_default_kernel = jax.nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def scaled_channels(channels: int, width: float) -> int:
    """A channel count multiplied by the network width factor, at least 1."""
    return max(1, round(channels * width))


def _uniform(bound: float) -> jax.nn.initializers.Initializer:
    """U(-bound, bound): torch.nn.Conv2d's default bias init with bound = 1/sqrt(fan_in)."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _pad_pairs(padding: int) -> tuple[tuple[int, int], tuple[int, int]]:
    return ((padding, padding), (padding, padding))


def encoder_conv(
    in_features: int, out_features: int, kernel_size: int, stride: int, padding: int, *, rngs: nnx.Rngs,
    conv_general_dilated=None,
) -> nnx.Conv:
    """A bias-free convolution with explicit symmetric zero padding (torchvision ResNet); its
    ``conv_general_dilated`` is hrjax's (``conv_general_dilated`` below) unless given."""
    return nnx.Conv(
        in_features,
        out_features,
        (kernel_size, kernel_size),
        strides=(stride, stride),
        padding=_pad_pairs(padding),
        use_bias=False,
        kernel_init=_kaiming_normal_fan_out,
        conv_general_dilated=conv_general_dilated or _conv_general_dilated,
        rngs=rngs,
    )


def decoder_conv(
    in_features: int, out_features: int, kernel_size: int, padding: int, *, rngs: nnx.Rngs
) -> nnx.Conv:
    """A stride-1 convolution with bias, zero padding and torch.nn.Conv2d's default init
    (hrjax's ``conv_general_dilated``)."""
    return nnx.Conv(
        in_features,
        out_features,
        (kernel_size, kernel_size),
        padding=_pad_pairs(padding),
        use_bias=True,
        kernel_init=_torch_default_kernel,
        bias_init=_uniform(1.0 / math.sqrt(in_features * kernel_size * kernel_size)),
        conv_general_dilated=_conv_general_dilated,
        rngs=rngs,
    )


_NHWC_HWIO = ("NHWC", "HWIO", "NHWC")


def _direct_conv(x, kernel, strides, padding):
    return jax.lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=_NHWC_HWIO)


def _direct_stride2_conv(x, kernel, padding):
    return _direct_conv(x, kernel, (2, 2), padding)


def space_to_depth_conv(x: ArrayLike, kernel: ArrayLike, padding) -> jax.Array:
    """A stride-2 convolution written as a stride-1 one on 2x2 blocks of pixels.

    (B, H, W, C) x (kh, kw, C, O) with ``padding`` ((top, bottom), (left, right)) -> the same
    (B, Ho, Wo, O) as ``lax.conv_general_dilated(x, kernel, (2, 2), padding)``: the input's 2x2
    blocks become 4C channels and the kernel, zero-padded to even size, a (kh/2, kw/2) kernel on
    them. Its input gradient is a plain stride-1 convolution, where the direct form's is a
    convolution of a zero-dilated cotangent.
    """
    x, kernel = jnp.asarray(x), jnp.asarray(kernel)
    batch, height, width, channels = x.shape
    kh, kw, _, out_features = kernel.shape
    (top, bottom), (left, right) = padding
    half_kh, half_kw = (kh + 1) // 2, (kw + 1) // 2
    out_h = (height + top + bottom - kh) // 2 + 1
    out_w = (width + left + right - kw) // 2 + 1
    # Exactly the rows and columns the outputs read, plus the zero ones the even kernel adds
    # (lax.pad crops when that is fewer than the padding asked for).
    padded_h, padded_w = 2 * (out_h - 1 + half_kh), 2 * (out_w - 1 + half_kw)
    zero = jnp.zeros((), x.dtype)
    x = jax.lax.pad(x, zero, ((0, 0, 0), (top, padded_h - height - top, 0),
                              (left, padded_w - width - left, 0), (0, 0, 0)))
    blocks = x.reshape(batch, padded_h // 2, 2, padded_w // 2, 2, channels)
    blocks = blocks.transpose(0, 1, 3, 2, 4, 5).reshape(batch, padded_h // 2, padded_w // 2, 4 * channels)
    kernel = jnp.pad(kernel, ((0, 2 * half_kh - kh), (0, 2 * half_kw - kw), (0, 0), (0, 0)))
    kernel = kernel.reshape(half_kh, 2, half_kw, 2, channels, out_features)
    kernel = kernel.transpose(0, 2, 1, 3, 4, 5).reshape(half_kh, half_kw, 4 * channels, out_features)
    return jax.lax.conv_general_dilated(blocks, kernel, (1, 1), "VALID", dimension_numbers=_NHWC_HWIO)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _stem_conv(x, kernel, padding):
    return _direct_stride2_conv(x, kernel, padding)


def _stem_conv_fwd(x, kernel, padding):
    return _direct_stride2_conv(x, kernel, padding), (x, kernel)


def _stem_conv_bwd(padding, residuals, cotangent):
    x, kernel = residuals

    def input_grad(use_blocks):
        conv = space_to_depth_conv if use_blocks else _direct_stride2_conv
        return lambda x, kernel, cotangent: jax.vjp(lambda x: conv(x, kernel, padding), x)[1](cotangent)[0]

    # XLA's CPU convolutions run the direct form's input gradient several times slower than the
    # block form's (docs/performance.md); GPUs and TPUs keep the direct form.
    x_grad = on_cpu(input_grad(True), input_grad(False))(x, kernel, cotangent)
    kernel_grad = jax.vjp(lambda kernel: _direct_stride2_conv(x, kernel, padding), kernel)[1](cotangent)[0]
    return x_grad, kernel_grad


_stem_conv.defvjp(_stem_conv_fwd, _stem_conv_bwd)


def _plain_nhwc(lhs, rhs, padding, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count,
                precision, kwargs) -> bool:
    """An undilated, ungrouped NHWC x HWIO convolution with explicit padding and default options."""
    return (
        lhs.ndim == 4
        and not isinstance(padding, str)
        and all(d is None or all(v == 1 for v in d) for d in (lhs_dilation, rhs_dilation))
        and feature_group_count == 1
        and precision is None
        and all(v is None for v in kwargs.values())
        and dimension_numbers == jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC_HWIO)
    )


def stem_conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                              dimension_numbers=None, feature_group_count=1, precision=None, **kwargs):
    """``lax.conv_general_dilated`` for ``nnx.Conv`` whose input gradient, for an undilated
    stride-2 NHWC convolution with explicit padding, is that of ``space_to_depth_conv``.

    Values and the kernel gradient are the direct convolution's; anything else goes to lax.
    The encoders' 7x7 stems use it: a PoseNet after the first takes a warped view whose gradient
    reaches the earlier PoseNets and the depth.
    """
    lhs, rhs = jnp.asarray(lhs), jnp.asarray(rhs)
    plain = tuple(window_strides) == (2, 2) and _plain_nhwc(
        lhs, rhs, padding, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count, precision, kwargs)
    if not plain:
        return jax.lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
            dimension_numbers=dimension_numbers, feature_group_count=feature_group_count,
            precision=precision, **kwargs)
    return _stem_conv(lhs, rhs, tuple((int(lo), int(hi)) for lo, hi in padding))


def patches_conv(x: ArrayLike, kernel: ArrayLike, strides: tuple[int, int], padding) -> jax.Array:
    """A convolution written as the matrix product of its input patches with the kernel.

    (B, H, W, C) x (kh, kw, C, O), ``strides`` (sh, sw), ``padding`` ((top, bottom), (left, right))
    -> the same (B, Ho, Wo, O) as ``lax.conv_general_dilated(x, kernel, strides, padding)``: the
    kh kw strided windows of the padded input side by side, (B, Ho, Wo, kh kw C), times the
    kernel as a (kh kw C, O) matrix. Its gradients are a matrix product (the kernel's) and a
    matrix product followed by shifted sums (the input's), no convolution.
    """
    x, kernel = jnp.asarray(x), jnp.asarray(kernel)
    batch, _, _, channels = x.shape
    kh, kw, _, out_features = kernel.shape
    (sh, sw), ((top, bottom), (left, right)) = strides, padding
    zero = jnp.zeros((), x.dtype)
    # lax.pad crops where a padding is negative, as the convolution does.
    x = jax.lax.pad(x, zero, ((0, 0, 0), (top, bottom, 0), (left, right, 0), (0, 0, 0)))
    out_h, out_w = (x.shape[1] - kh) // sh + 1, (x.shape[2] - kw) // sw + 1
    windows = [
        jax.lax.slice(x, (0, i, j, 0), (batch, i + (out_h - 1) * sh + 1, j + (out_w - 1) * sw + 1, channels),
                      (1, sh, sw, 1))
        for i in range(kh) for j in range(kw)
    ]
    patches = windows[0] if len(windows) == 1 else jnp.concatenate(windows, axis=-1)
    matrix = kernel.reshape(kh * kw * channels, out_features)  # HWIO: rows in (i, j, c) order
    return jax.lax.dot_general(patches, matrix, (((3,), (0,)), ((), ())))


# "0" traces every convolution with lax's form (the benchmarks compare the two in one process).
CONV_PATCHES_ENV = "HRJAX_CONV_PATCHES"


def patches_enabled() -> bool:
    """Whether ``conv_general_dilated`` may pick ``patches_conv``: unless $HRJAX_CONV_PATCHES is 0
    (read at trace time)."""
    return os.environ.get(CONV_PATCHES_ENV, "1") != "0"


def use_patches(x_shape: tuple[int, ...], kernel_shape: tuple[int, ...], strides: tuple[int, int],
                padding) -> bool:
    """Whether an NHWC convolution of these static shapes runs as ``patches_conv`` on CPU: where
    its output is no taller or no wider than the kernel.

    There XLA's CPU convolutions (and their gradients) run up to 40 times slower than the same
    work as a matrix product: the deepest features of small images (512 channels at 2x3 for
    64x96 images; ``benchmarks/bench_conv_forms.py``, docs/performance.md). Elsewhere lax's
    convolution is as fast or faster, several times so on wide maps with few channels.
    """
    (top, bottom), (left, right) = padding
    out_h = (x_shape[1] + top + bottom - kernel_shape[0]) // strides[0] + 1
    out_w = (x_shape[2] + left + right - kernel_shape[1]) // strides[1] + 1
    return out_h <= kernel_shape[0] or out_w <= kernel_shape[1]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _cpu_patches_conv(x, kernel, strides, padding):
    return on_cpu(lambda x, k: patches_conv(x, k, strides, padding),
                  lambda x, k: _direct_conv(x, k, strides, padding))(x, kernel)


def _cpu_patches_conv_fwd(x, kernel, strides, padding):
    return _cpu_patches_conv(x, kernel, strides, padding), (x, kernel)


def _cpu_patches_conv_bwd(strides, padding, residuals, cotangent):
    def grads(conv):
        return lambda x, kernel, cotangent: jax.vjp(lambda x, k: conv(x, k, strides, padding), x, kernel)[1](
            cotangent)

    # Residuals are the inputs: the patches are recomputed here rather than kept (kh kw times
    # the input) from the forward pass.
    return on_cpu(grads(patches_conv), grads(_direct_conv))(*residuals, cotangent)


_cpu_patches_conv.defvjp(_cpu_patches_conv_fwd, _cpu_patches_conv_bwd)


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, precision=None, **kwargs):
    """``lax.conv_general_dilated`` for ``nnx.Conv``, as ``patches_conv`` (values and both
    gradients) on CPU where ``use_patches`` says so for the static shapes; lax's otherwise.

    GPUs and TPUs always get lax's convolution (``on_cpu``); so do dilated, grouped and
    non-NHWC convolutions, string paddings and explicit precisions, and all of them when
    ``patches_enabled()`` is false.
    """
    lhs, rhs = jnp.asarray(lhs), jnp.asarray(rhs)
    if patches_enabled() and _plain_nhwc(lhs, rhs, padding, lhs_dilation, rhs_dilation, dimension_numbers,
                                         feature_group_count, precision, kwargs):
        pads = tuple((int(lo), int(hi)) for lo, hi in padding)
        strides = tuple(int(s) for s in window_strides)
        if use_patches(lhs.shape, rhs.shape, strides, pads):
            return _cpu_patches_conv(lhs, rhs, strides, pads)
    return jax.lax.conv_general_dilated(
        lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
        dimension_numbers=dimension_numbers, feature_group_count=feature_group_count,
        precision=precision, **kwargs)


# The constructors above take an argument of that name.
_conv_general_dilated = conv_general_dilated


@functools.partial(jax.checkpoint, static_argnums=(5,))
def _normalize(x, mean, var, scale, bias, epsilon: float) -> jax.Array:
    # flax's arithmetic, in its order. Rematerialised: the backward pass recomputes x - mean
    # from x (which the variance's gradient keeps anyway) inside its own fusions instead of
    # holding a second activation-sized copy of every normalised activation.
    y = x - mean
    multiplier = jax.lax.rsqrt(var + epsilon) * scale
    return y * multiplier + bias


class BatchNorm(nnx.BatchNorm):
    """``nnx.BatchNorm`` over the last axis with the same variables, values and statistics,
    whose normalisation keeps only its input for the backward pass (``_normalize``)."""

    def __call__(self, x: ArrayLike, use_running_average: bool | None = None) -> jax.Array:
        x = jnp.asarray(x)
        if use_running_average is None:
            use_running_average = self.use_running_average
        if use_running_average:
            mean, var = self.mean[...], self.var[...]
        else:
            axes = tuple(range(x.ndim - 1))
            mean, mean_sq = x.mean(axes), jax.lax.square(x).mean(axes)
            if self.axis_name is not None:  # one collective for both, as flax does
                mean, mean_sq = jax.lax.pmean(jnp.stack([mean, mean_sq]), self.axis_name)
            var = jnp.maximum(0.0, mean_sq - jax.lax.square(mean))
            momentum = self.momentum
            # set_value, not `[...] =`: flax's indexed store compares the shardings of the old and
            # new value, and a tracer's missing sharding builds an error message that walks the
            # whole trace (half of the step's tracing time at 40 BatchNorms).
            self.mean.set_value(jax.lax.stop_gradient(momentum * self.mean[...] + (1 - momentum) * mean))
            self.var.set_value(jax.lax.stop_gradient(momentum * self.var[...] + (1 - momentum) * var))
        return _normalize(x, mean, var, self.scale[...], self.bias[...], self.epsilon)


def batch_norm(num_features: int, *, bn_axis_name: str | None, rngs: nnx.Rngs) -> BatchNorm:
    """BatchNorm with torch's constants; statistics synchronised over ``bn_axis_name`` if given."""
    return BatchNorm(
        num_features,
        momentum=BN_MOMENTUM,
        epsilon=BN_EPSILON,
        axis_name=bn_axis_name,
        rngs=rngs,
    )


def reflect_pad(x: ArrayLike, padding: int = 1) -> jax.Array:
    """(B, H, W, C) -> (B, H + 2p, W + 2p, C), mirrored without repeating the edge (ReflectionPad2d)."""
    return jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)), mode="reflect")


class ReflectConv3x3(nnx.Module):
    """Reflection padding by 1 then a 3x3 convolution with bias (Monodepth2's Conv3x3)."""

    def __init__(self, in_features: int, out_features: int, *, rngs: nnx.Rngs):
        self.conv = decoder_conv(in_features, out_features, 3, 0, rngs=rngs)

    def __call__(self, x: ArrayLike) -> jax.Array:
        return self.conv(reflect_pad(x, 1))


class ConvBlock(nnx.Module):
    """ReflectConv3x3 followed by ELU (Monodepth2's ConvBlock)."""

    def __init__(self, in_features: int, out_features: int, *, rngs: nnx.Rngs):
        self.conv = ReflectConv3x3(in_features, out_features, rngs=rngs)

    def __call__(self, x: ArrayLike) -> jax.Array:
        return jax.nn.elu(self.conv(x))


def _shift(x: jax.Array, axis: int, step: int, fill: float) -> jax.Array:
    """x[i + step] along ``axis`` (step = -1 or 1), ``fill`` where that falls outside."""
    edge = jnp.full_like(jax.lax.slice_in_dim(x, 0, 1, axis=axis), fill)
    if step < 0:
        return jnp.concatenate([edge, jax.lax.slice_in_dim(x, 0, x.shape[axis] - 1, axis=axis)], axis)
    return jnp.concatenate([jax.lax.slice_in_dim(x, 1, x.shape[axis], axis=axis), edge], axis)


# Window offset d = 0, 1, 2 of output o reads input 2o - 1 + d: (parity, shift) of that input.
_OFFSETS = ((1, -1), (0, 0), (1, 0))


def _pool_planes(x: jax.Array) -> list[list[jax.Array]]:
    """(B, H, W, C), H and W even -> planes[py][px] = x[:, py::2, px::2] (B, H/2, W/2, C)."""
    b, h, w, c = x.shape
    xr = x.reshape(b, h // 2, 2, w // 2, 2, c)
    return [[xr[:, :, py, :, px, :] for px in range(2)] for py in range(2)]


def _pool_window(planes, dy: int, dx: int) -> jax.Array:
    """The input each output sees at window offset (dy, dx); -inf outside the image."""
    (py, sy), (px, sx) = _OFFSETS[dy], _OFFSETS[dx]
    view = planes[py][px]
    if sx:
        view = _shift(view, 2, sx, -jnp.inf)
    if sy:
        view = _shift(view, 1, sy, -jnp.inf)
    return view


def _reduce_window_max_pool(x: jax.Array) -> jax.Array:
    # A Python -inf init lets lax recognise the max monoid (reduce_window_max, differentiable).
    return jax.lax.reduce_window(
        x,
        -jnp.inf,
        jax.lax.max,
        window_dimensions=(1, 3, 3, 1),
        window_strides=(1, 2, 2, 1),
        padding=((0, 0), (1, 1), (1, 1), (0, 0)),
    )


def max_pool_3x3_s2(x: ArrayLike) -> jax.Array:
    """3x3 max-pool, stride 2, padding 1 with -inf (torch.nn.MaxPool2d(3, 2, 1)).

    The gradient goes to the first maximum of each window in row-major order (select-and-scatter's
    and torch's rule). For even H and W it is built from the 4 stride-2 planes of the input with
    fused elementwise ops: ``reduce_window``'s select-and-scatter backward on CPU was many times
    slower than torch's max-pool backward (docs/performance.md).
    """
    x = jnp.asarray(x)
    if x.ndim != 4 or x.shape[1] % 2 or x.shape[2] % 2:
        return _reduce_window_max_pool(x)
    return _max_pool_even(x)


@jax.custom_vjp
def _max_pool_even(x: jax.Array) -> jax.Array:
    planes = _pool_planes(x)
    y = _pool_window(planes, 0, 0)
    for k in range(1, 9):
        y = jnp.maximum(y, _pool_window(planes, *divmod(k, 3)))
    return y


def _max_pool_even_fwd(x):
    y = _max_pool_even(x)
    return y, (x, y)


def _max_pool_even_bwd(residuals, cotangent):
    x, y = residuals
    planes = _pool_planes(x)
    zero = jnp.zeros((), cotangent.dtype)
    taken = jnp.zeros(y.shape, bool)
    grads = [[None, None], [None, None]]
    for k in range(9):
        dy, dx = divmod(k, 3)
        first = (_pool_window(planes, dy, dx) == y) & ~taken
        taken = taken | first
        contribution = jnp.where(first, cotangent, zero)
        (py, sy), (px, sx) = _OFFSETS[dy], _OFFSETS[dx]
        # Output o read input o + s of its plane, so input i gets the cotangent of output i - s.
        if sy:
            contribution = _shift(contribution, 1, -sy, 0.0)
        if sx:
            contribution = _shift(contribution, 2, -sx, 0.0)
        grads[py][px] = contribution if grads[py][px] is None else grads[py][px] + contribution
    b, h, w, c = x.shape
    rows = [jnp.stack(grads[py], axis=3) for py in range(2)]  # (B, H/2, W/2, 2, C)
    return (jnp.stack(rows, axis=2).reshape(b, h, w, c),)


_max_pool_even.defvjp(_max_pool_even_fwd, _max_pool_even_bwd)


def upsample_nearest_x2(x: ArrayLike) -> jax.Array:
    """(B, H, W, C) -> (B, 2H, 2W, C), every pixel repeated 2x2 (nearest neighbour)."""
    b, h, w, c = jnp.shape(x)
    x = jnp.broadcast_to(jnp.asarray(x)[:, :, None, :, None, :], (b, h, 2, w, 2, c))
    return x.reshape(b, 2 * h, 2 * w, c)


def count_params(module: nnx.Module, variable_type: type = nnx.Param) -> int:
    """Number of scalars in the module's variables of ``variable_type`` (trainable ones by default)."""
    leaves = jax.tree_util.tree_leaves(nnx.state(module, variable_type))
    return sum(int(math.prod(jnp.shape(leaf))) for leaf in leaves)
