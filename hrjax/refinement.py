"""Hierarchical pose refinement: a coarse pose, then residual poses on virtual views (DESIGN 2.1)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
from jax.typing import ArrayLike

from hrjax.geometry import compose, inverse_warp, pose_vec_to_mat

PoseNetFn = Callable[[jax.Array, jax.Array], jax.Array]

COMPOSE_ORDERS = ("consistent", "paper")

_warp_batch = jax.vmap(lambda image, depth, T, K: inverse_warp(image, depth, T, K)[0])


def compose_residual(T_m: ArrayLike, T_residual: ArrayLike, order: str = "consistent") -> jax.Array:
    """T_(m+1) from the current pose and the residual seen on the virtual view.

    The virtual view X^w_m = inverse_warp(ref, D_tgt, T_m) is what a camera V with
    T_ref_from_V = T_m would see, so a perfect estimator returns T_V_from_tgt = inv(T_m) T_true
    and the consistent update is T_m @ T^r ("consistent"). The paper writes T^r @ T_m ("paper").
    """
    if order == "consistent":
        return compose(T_m, T_residual)
    if order == "paper":
        return compose(T_residual, T_m)
    raise ValueError(f"compose order {order!r} is not one of {COMPOSE_ORDERS}")


def refine_poses(
    pose_nets: Sequence[PoseNetFn],
    target: ArrayLike,
    reference: ArrayLike,
    tgt_depth: ArrayLike,
    K: ArrayLike,
    *,
    order: str = "consistent",
) -> list[jax.Array]:
    """Runs the chain of M PoseNets on one ordered pair.

    Args:
      pose_nets: M callables ``(target, reference) -> (B, 6)`` pose vectors of T_ref_from_tgt.
      target, reference: (B, H, W, 3) images.
      tgt_depth: (B, H, W) depth of the target, used (under stop_gradient) to build the virtual
        views; poses keep their gradients through the whole chain.
      K: (B, 3, 3) intrinsics.

    Returns:
      M poses T_1..T_M, each (B, 4, 4) T_ref_from_tgt; T_M is the most refined.
    """
    depth = jax.lax.stop_gradient(tgt_depth)
    T = pose_vec_to_mat(pose_nets[0](target, reference))
    poses = [T]
    for pose_net in pose_nets[1:]:
        virtual_view = _warp_batch(reference, depth, T, K)
        T_residual = pose_vec_to_mat(pose_net(target, virtual_view))
        T = compose_residual(T, T_residual, order)
        poses.append(T)
    return poses
