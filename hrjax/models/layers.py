"""Building blocks shared by the encoder and the decoders (NHWC, PyTorch-equivalent init)."""

from __future__ import annotations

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


def batch_norm(num_features: int, *, bn_axis_name: str | None, rngs: nnx.Rngs) -> nnx.BatchNorm:
    """BatchNorm with torch's constants; statistics synchronised over ``bn_axis_name`` if given."""
    return nnx.BatchNorm(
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


def max_pool_3x3_s2(x: ArrayLike) -> jax.Array:
    """3x3 max-pool, stride 2, padding 1 with -inf (torch.nn.MaxPool2d(3, 2, 1))."""
    # A Python -inf init lets lax recognise the max monoid (reduce_window_max, differentiable).
    return jax.lax.reduce_window(
        jnp.asarray(x),
        -jnp.inf,
        jax.lax.max,
        window_dimensions=(1, 3, 3, 1),
        window_strides=(1, 2, 2, 1),
        padding=((0, 0), (1, 1), (1, 1), (0, 0)),
    )


def upsample_nearest_x2(x: ArrayLike) -> jax.Array:
    """(B, H, W, C) -> (B, 2H, 2W, C), every pixel repeated 2x2 (nearest neighbour)."""
    b, h, w, c = jnp.shape(x)
    x = jnp.broadcast_to(jnp.asarray(x)[:, :, None, :, None, :], (b, h, 2, w, 2, c))
    return x.reshape(b, 2 * h, 2 * w, c)


def count_params(module: nnx.Module, variable_type: type = nnx.Param) -> int:
    """Number of scalars in the module's variables of ``variable_type`` (trainable ones by default)."""
    leaves = jax.tree_util.tree_leaves(nnx.state(module, variable_type))
    return sum(int(math.prod(jnp.shape(leaf))) for leaf in leaves)
