"""HRModel: one DepthNet, M PoseNets with separate weights, and the learnable loss weights."""

from __future__ import annotations

import os

import jax.numpy as jnp
from flax import nnx

from hrjax.errors import HrjaxError
from hrjax.models.depth_net import DepthNet
from hrjax.models.pose_net import PoseNet
from hrjax.models.pretrained import load_resnet18_npz, read_resnet18_npz


class HRModel(nnx.Module):
    """The networks of the method: ``depth_net``, ``pose_nets`` (N_P1 .. N_PM), ``w_t``, ``w_q``.

    ``w_t`` and ``w_q`` are the learnable float32 scalars of the supervised augmentation loss
    ``||t - t_aug|| exp(-w_t) + w_t + ||q - q_aug|| exp(-w_q) + w_q``.
    """

    def __init__(
        self,
        num_pose_nets: int,
        width: float = 1.0,
        w_t_init: float = 0.0,
        w_q_init: float = -3.0,
        *,
        bn_axis_name: str | None = None,
        rngs: nnx.Rngs,
    ):
        if isinstance(num_pose_nets, bool) or not isinstance(num_pose_nets, int) or num_pose_nets < 1:
            raise HrjaxError(f"HRModel: num_pose_nets must be an integer >= 1, got {num_pose_nets!r}")
        self.depth_net = DepthNet(width, bn_axis_name=bn_axis_name, rngs=rngs)
        self.pose_nets = nnx.List(
            [PoseNet(width, bn_axis_name=bn_axis_name, rngs=rngs) for _ in range(num_pose_nets)]
        )
        self.w_t = nnx.Param(jnp.asarray(w_t_init, dtype=jnp.float32))
        self.w_q = nnx.Param(jnp.asarray(w_q_init, dtype=jnp.float32))


def load_pretrained_encoders(model: HRModel, path: str | os.PathLike) -> None:
    """Load an ImageNet ResNet18 .npz (tools/convert_resnet18.py) into every encoder of ``model``.

    The DepthNet encoder takes the weights as they are; each PoseNet encoder gets conv1 repeated
    over its 6 input channels and divided by 2. Raises HrjaxError on any key or shape mismatch.
    """
    weights = read_resnet18_npz(path)
    load_resnet18_npz(model.depth_net.encoder, path, weights=weights)
    for pose_net in model.pose_nets:
        load_resnet18_npz(pose_net.encoder, path, weights=weights)
