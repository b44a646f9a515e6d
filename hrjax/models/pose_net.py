"""PoseNet: ResNet18 on the 6-channel (target, reference) pair + Monodepth2's pose decoder."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import ArrayLike

from hrjax.errors import HrjaxError
from hrjax.models.layers import decoder_conv, scaled_channels
from hrjax.models.resnet import ResNet18Encoder

POSE_DECODER_CHANNELS = 256
# Monodepth2 scales the raw pose output so that a fresh network predicts near-identity poses.
POSE_SCALE = 0.01


class PoseDecoder(nnx.Module):
    """Monodepth2's PoseDecoder for one pair: 1x1 squeeze, two 3x3 convs, 1x1 to 6, spatial mean."""

    def __init__(self, encoder_channels: int, width: float = 1.0, *, rngs: nnx.Rngs):
        channels = scaled_channels(POSE_DECODER_CHANNELS, width)
        self.squeeze = decoder_conv(encoder_channels, channels, 1, 0, rngs=rngs)
        self.pose_0 = decoder_conv(channels, channels, 3, 1, rngs=rngs)
        self.pose_1 = decoder_conv(channels, channels, 3, 1, rngs=rngs)
        self.pose_2 = decoder_conv(channels, 6, 1, 0, rngs=rngs)

    def __call__(self, feature: jax.Array) -> jax.Array:
        """(B, h, w, C) coarsest encoder feature -> (B, 6) pose vector, already times 0.01."""
        x = jax.nn.relu(self.squeeze(feature))
        x = jax.nn.relu(self.pose_0(x))
        x = jax.nn.relu(self.pose_1(x))
        x = self.pose_2(x)
        return POSE_SCALE * jnp.mean(x, axis=(1, 2))


class PoseNet(nnx.Module):
    """(target, reference) images -> (B, 6) vector of T_ref_from_tgt: (axis-angle, translation)."""

    def __init__(self, width: float = 1.0, *, bn_axis_name: str | None = None, rngs: nnx.Rngs):
        self.encoder = ResNet18Encoder(6, width, bn_axis_name=bn_axis_name, rngs=rngs)
        self.decoder = PoseDecoder(self.encoder.num_channels[-1], width, rngs=rngs)

    def __call__(self, target: ArrayLike, reference: ArrayLike) -> jax.Array:
        """target, reference (B, H, W, 3) in [0, 1] -> (B, 6); normalisation happens in the encoder."""
        target = jnp.asarray(target)
        reference = jnp.asarray(reference)
        if target.shape != reference.shape:
            raise HrjaxError(
                f"PoseNet: target {tuple(target.shape)} and reference {tuple(reference.shape)} "
                "must have the same shape"
            )
        pair = jnp.concatenate([target, reference], axis=-1)
        return self.decoder(self.encoder(pair)[-1])
