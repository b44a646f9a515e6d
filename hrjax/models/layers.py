"""Building blocks shared by the encoder and the decoders (NHWC, PyTorch-equivalent init)."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import ArrayLike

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
    in_features: int, out_features: int, kernel_size: int, stride: int, padding: int, *, rngs: nnx.Rngs
) -> nnx.Conv:
    """A bias-free convolution with explicit symmetric zero padding (torchvision ResNet)."""
    return nnx.Conv(
        in_features,
        out_features,
        (kernel_size, kernel_size),
        strides=(stride, stride),
        padding=_pad_pairs(padding),
        use_bias=False,
        kernel_init=_kaiming_normal_fan_out,
        rngs=rngs,
    )


def decoder_conv(
    in_features: int, out_features: int, kernel_size: int, padding: int, *, rngs: nnx.Rngs
) -> nnx.Conv:
    """A stride-1 convolution with bias, zero padding and torch.nn.Conv2d's default init."""
    return nnx.Conv(
        in_features,
        out_features,
        (kernel_size, kernel_size),
        padding=_pad_pairs(padding),
        use_bias=True,
        kernel_init=_torch_default_kernel,
        bias_init=_uniform(1.0 / math.sqrt(in_features * kernel_size * kernel_size)),
        rngs=rngs,
    )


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
            self.mean[...] = jax.lax.stop_gradient(momentum * self.mean[...] + (1 - momentum) * mean)
            self.var[...] = jax.lax.stop_gradient(momentum * self.var[...] + (1 - momentum) * var)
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
