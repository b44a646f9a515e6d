"""Hierarchical pose refinement: a coarse pose, then residuals on virtual views (design.md 2.1)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.choices import COMPOSE_ORDERS
from hrjax.errors import HrjaxError
from hrjax.geometry import compose, inverse_warp, pose_vec_to_mat

PoseNetFn = Callable[[jax.Array, jax.Array], jax.Array]


_warp_batch = jax.vmap(lambda image, depth, T, K: inverse_warp(image, depth, T, K)[0])


def check_order(order: str) -> None:
    """Raises HrjaxError unless ``order`` is one of COMPOSE_ORDERS."""
    if order not in COMPOSE_ORDERS:
        raise HrjaxError(
            f"compose order {order!r} is not one of {', '.join(COMPOSE_ORDERS)} "
            "(loss.compose_order)"
        )


def compose_residual(T_m: ArrayLike, T_residual: ArrayLike, order: str = "consistent") -> jax.Array:
    """T_(m+1) from the current pose and the residual seen on the virtual view.

    The virtual view X^w_m = inverse_warp(ref, D_tgt, T_m) is (up to reusing the target's depth)
    what a camera V with T_ref_from_V = T_m would see, so a perfect estimator on (target, X^w_m)
    returns T_V_from_tgt = inv(T_m) T_true and the consistent update is T_m @ T^r
    ("consistent"). The paper writes T^r @ T_m ("paper"). (4, 4) or batched (..., 4, 4).
    """
    check_order(order)
    if order == "consistent":
        return compose(T_m, T_residual)
    return compose(T_residual, T_m)


def refine_poses(
    pose_nets: Sequence[PoseNetFn],
    target: ArrayLike,
    reference: ArrayLike,
    tgt_depth: ArrayLike,
    K: ArrayLike,
    *,
    order: str = "consistent",
    warp_pose: ArrayLike | None = None,
) -> list[jax.Array]:
    """Runs the chain of M PoseNets on one ordered pair.

    Args:
      pose_nets: M callables ``(target, reference) -> (B, 6)`` pose vectors of T_ref_from_tgt.
      target, reference: (B, H, W, 3) images.
      tgt_depth: (B, H, W) depth of the target, used (under stop_gradient) to build the virtual
        views; poses keep their gradients through the whole chain.
      K: (B, 3, 3) intrinsics.
      order: "consistent" (T_(m+1) = T_m @ T^r_m, the default) or "paper" (T^r_m @ T_m).
      warp_pose: None, or (B, 4, 4) T_x: the virtual views are ``inverse_warp(reference,
        tgt_depth, T_m @ T_x, K)``, for a target whose depth is not known but that of a frame
        X_x with T_target_from_x = T_x is (the official inverse augmentation chain: X_x = X^t,
        the target X^t_aug, T_x = T_aug). No gradient flows into T_x.

    Returns:
      M poses T_1..T_M, each (B, 4, 4) T_ref_from_tgt; T_M is the most refined.
    """
    check_order(order)
    pose_nets = list(pose_nets)
    if not pose_nets:
        raise HrjaxError("refine_poses: needs at least one pose network")
    depth = jax.lax.stop_gradient(tgt_depth)
    if warp_pose is not None:
        warp_pose = jax.lax.stop_gradient(jnp.asarray(warp_pose))
    T = pose_vec_to_mat(pose_nets[0](target, reference))
    poses = [T]
    for pose_net in pose_nets[1:]:
        T_warp = T if warp_pose is None else compose(T, warp_pose)
        virtual_view = _warp_batch(reference, depth, T_warp, K)
        T_residual = pose_vec_to_mat(pose_net(target, virtual_view))
        T = compose_residual(T, T_residual, order)
        poses.append(T)
    return poses
