"""DepthNet: ResNet18 encoder + Monodepth2's depth decoder, disparities at four scales."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import ArrayLike

from hrjax.models.layers import ConvBlock, ReflectConv3x3, scaled_channels, upsample_nearest_x2
from hrjax.models.resnet import ResNet18Encoder

# Monodepth2's decoder widths, one per decoder level (level i works at 1/2^i of the input).
DECODER_CHANNELS = (16, 32, 64, 128, 256)
NUM_SCALES = 4
# disparity = DISP_SCALE * sigmoid + MIN_DISP (official code and SC-SfM), so depth < 100.
DISP_SCALE = 10.0
MIN_DISP = 0.01


class DepthDecoder(nnx.Module):
    """Monodepth2's DepthDecoder: per level, ConvBlock, nearest x2 upsample, skip concat, ConvBlock."""

    def __init__(self, encoder_channels: Sequence[int], width: float = 1.0, *, rngs: nnx.Rngs):
        enc = tuple(encoder_channels)
        dec = tuple(scaled_channels(c, width) for c in DECODER_CHANNELS)
        # Index i of each list is decoder level i (Monodepth2's upconv(i, 0), upconv(i, 1)).
        self.upconv_0 = nnx.List(
            [ConvBlock(enc[4] if i == 4 else dec[i + 1], dec[i], rngs=rngs) for i in range(5)]
        )
        self.upconv_1 = nnx.List(
            [ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i], rngs=rngs) for i in range(5)]
        )
        self.dispconv = nnx.List([ReflectConv3x3(dec[s], 1, rngs=rngs) for s in range(NUM_SCALES)])

    def __call__(self, features: Sequence[jax.Array]) -> tuple[jax.Array, ...]:
        """5 encoder features -> 4 sigmoid maps (B, H/2^s, W/2^s), s = 0 (finest) .. 3."""
        x = features[-1]
        sigmoids = [None] * NUM_SCALES
        for i in range(4, -1, -1):
            x = upsample_nearest_x2(self.upconv_0[i](x))
            if i > 0:
                x = jnp.concatenate([x, features[i - 1]], axis=-1)
            x = self.upconv_1[i](x)
            if i < NUM_SCALES:
                sigmoids[i] = jax.nn.sigmoid(self.dispconv[i](x)[..., 0])
        return tuple(sigmoids)


class DepthNet(nnx.Module):
    """Image (B, H, W, 3) in [0, 1] -> 4 disparities, finest first; disparity = 10 sigmoid + 0.01."""

    def __init__(self, width: float = 1.0, *, bn_axis_name: str | None = None, rngs: nnx.Rngs):
        self.encoder = ResNet18Encoder(3, width, bn_axis_name=bn_axis_name, rngs=rngs)
        self.decoder = DepthDecoder(self.encoder.num_channels, width, rngs=rngs)

    def __call__(self, image: ArrayLike) -> tuple[jax.Array, ...]:
        """(B, H, W, 3) -> ((B, H, W), (B, H/2, W/2), (B, H/4, W/4), (B, H/8, W/8)) disparities."""
        sigmoids = self.decoder(self.encoder(image))
        return tuple(DISP_SCALE * s + MIN_DISP for s in sigmoids)
