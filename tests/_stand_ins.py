"""Small NNX stand-ins for the HRModel: the objective's plumbing without the real networks'
compile time (BatchNorm, nnx.List, the w_t / w_q Params)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx


class StandInPoseNet(nnx.Module):
    """Image statistics of the pair -> BatchNorm -> Linear -> (B, 6) small pose vector."""

    def __init__(self, rngs: nnx.Rngs, axis_name: str | None = None):
        self.norm = nnx.BatchNorm(12, axis_name=axis_name, rngs=rngs)
        self.linear = nnx.Linear(12, 6, rngs=rngs)

    def __call__(self, target, reference):
        features = jnp.concatenate(
            [
                jnp.mean(target, axis=(1, 2)),
                jnp.mean(reference, axis=(1, 2)),
                jnp.std(target, axis=(1, 2)),
                jnp.std(reference, axis=(1, 2)),
            ],
            axis=-1,
        )
        return 0.01 * self.linear(self.norm(features))


class StandInDepthNet(nnx.Module):
    """(B, H, W, 3) -> 4 disparities from a per-pixel linear map of the colour (for plumbing)."""

    def __init__(self, rngs: nnx.Rngs):
        self.linear = nnx.Linear(3, 1, rngs=rngs)

    def __call__(self, images):
        disp = 10.0 * jax.nn.sigmoid(self.linear(images)[..., 0]) + 0.01
        n, h, w = disp.shape
        return tuple(jax.image.resize(disp, (n, h >> s, w >> s), "linear") for s in range(4))


class StandInModel(nnx.Module):
    """An HRModel's interface (depth_net, two pose_nets, w_t, w_q) for objective.total_loss;
    ``axis_name`` synchronises the PoseNets' BatchNorms over that axis, as the train step's."""

    def __init__(self, rngs: nnx.Rngs, w_t_init: float = 0.0, w_q_init: float = -3.0,
                 axis_name: str | None = None):
        self.depth_net = StandInDepthNet(rngs)
        self.pose_nets = nnx.List([StandInPoseNet(rngs, axis_name), StandInPoseNet(rngs, axis_name)])
        self.w_t = nnx.Param(jnp.asarray(w_t_init))
        self.w_q = nnx.Param(jnp.asarray(w_q_init))
