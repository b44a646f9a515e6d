"""ResNet18 encoder, layer for layer torchvision's ``resnet18`` without its classifier (NHWC).

Paddings are explicit, as in torchvision: flax's 'SAME' pads (2, 3) at stride 2 where torch pads
(3, 3), which would shift every feature map by a pixel against pretrained weights.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import ArrayLike

from hrjax.errors import HrjaxError
from hrjax.models.layers import batch_norm, encoder_conv, max_pool_3x3_s2, scaled_channels, stem_conv_general_dilated

# Channels of the five features of torchvision's resnet18 (conv1, layer1..layer4).
RESNET18_CHANNELS = (64, 64, 128, 256, 512)
# Monodepth2's input normalisation (one mean and std for every channel).
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225
# The coarsest feature is at 1/32 of the input resolution.
DOWNSAMPLING = 32


class BasicBlock(nnx.Module):
    """Two 3x3 conv + BN with a residual; a 1x1 conv + BN shortcut where the shape changes."""

    def __init__(
        self, in_features: int, out_features: int, stride: int, *, bn_axis_name: str | None, rngs: nnx.Rngs
    ):
        self.conv1 = encoder_conv(in_features, out_features, 3, stride, 1, rngs=rngs)
        self.bn1 = batch_norm(out_features, bn_axis_name=bn_axis_name, rngs=rngs)
        self.conv2 = encoder_conv(out_features, out_features, 3, 1, 1, rngs=rngs)
        self.bn2 = batch_norm(out_features, bn_axis_name=bn_axis_name, rngs=rngs)
        if stride != 1 or in_features != out_features:
            self.downsample_conv = encoder_conv(in_features, out_features, 1, stride, 0, rngs=rngs)
            self.downsample_bn = batch_norm(out_features, bn_axis_name=bn_axis_name, rngs=rngs)
        else:
            self.downsample_conv = None
            self.downsample_bn = None

    def __call__(self, x: jax.Array) -> jax.Array:
        out = jax.nn.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        shortcut = x if self.downsample_conv is None else self.downsample_bn(self.downsample_conv(x))
        return jax.nn.relu(out + shortcut)


class ResNet18Encoder(nnx.Module):
    """ResNet18 feature extractor on ``in_channels``-channel images (3 for one image, 6 for a pair).

    Attribute names follow torchvision's state-dict keys (``layer2[0].downsample_conv`` is
    ``layer2.0.downsample.0``) so that pretrained weights map one to one.
    """

    def __init__(
        self,
        in_channels: int = 3,
        width: float = 1.0,
        *,
        bn_axis_name: str | None = None,
        rngs: nnx.Rngs,
    ):
        if in_channels < 1:
            raise HrjaxError(f"ResNet18Encoder: in_channels must be positive, got {in_channels}")
        if not width > 0:
            raise HrjaxError(f"ResNet18Encoder: width must be positive, got {width}")
        channels = tuple(scaled_channels(c, width) for c in RESNET18_CHANNELS)
        self.in_channels = in_channels
        self.num_channels = channels
        self.conv1 = encoder_conv(in_channels, channels[0], 7, 2, 3, rngs=rngs,
                                  conv_general_dilated=stem_conv_general_dilated)
        self.bn1 = batch_norm(channels[0], bn_axis_name=bn_axis_name, rngs=rngs)

        def layer(in_features: int, out_features: int, stride: int) -> nnx.List:
            return nnx.List(
                [
                    BasicBlock(in_features, out_features, stride, bn_axis_name=bn_axis_name, rngs=rngs),
                    BasicBlock(out_features, out_features, 1, bn_axis_name=bn_axis_name, rngs=rngs),
                ]
            )

        self.layer1 = layer(channels[0], channels[1], 1)
        self.layer2 = layer(channels[1], channels[2], 2)
        self.layer3 = layer(channels[2], channels[3], 2)
        self.layer4 = layer(channels[3], channels[4], 2)

    def __call__(self, images: ArrayLike) -> tuple[jax.Array, ...]:
        """(B, H, W, in_channels) in [0, 1] -> 5 features at H/2, H/4, H/8, H/16, H/32.

        The input is normalised here ((x - 0.45) / 0.225); H and W must be multiples of 32.
        """
        x = jnp.asarray(images)
        check_image_shape(x.shape, self.in_channels, "ResNet18Encoder")
        x = (x - IMAGE_MEAN) / IMAGE_STD
        x = jax.nn.relu(self.bn1(self.conv1(x)))
        features = [x]
        x = max_pool_3x3_s2(x)
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            for block in layer:
                x = block(x)
            features.append(x)
        return tuple(features)


def check_image_shape(shape: tuple[int, ...], channels: int, where: str) -> None:
    """Raise HrjaxError unless ``shape`` is (B, H, W, channels) with H, W multiples of 32."""
    if len(shape) != 4 or shape[-1] != channels:
        raise HrjaxError(f"{where}: expected images of shape (B, H, W, {channels}), got {tuple(shape)}")
    height, width = shape[1], shape[2]
    if height % DOWNSAMPLING or width % DOWNSAMPLING or height == 0 or width == 0:
        raise HrjaxError(
            f"{where}: image size {height}x{width} (HxW) must be a positive multiple of "
            f"{DOWNSAMPLING} in both dimensions"
        )
