"""The augmented view X^t_aug: forward warp through T_aug, then the hole filling (design.md 2.3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.augment.holes import (
    collision_free_hits,
    diffuse_fill,
    gauss_padding,
    hole_masks,
    telea_fill_timed,
)
from hrjax.augment.sharpen import sharpen_depth
from hrjax.choices import FILLERS, PADDINGS
from hrjax.geometry import forward_warp, landing_counts


def augment_view_timed(
    image: ArrayLike,
    depth: ArrayLike,
    T_aug: ArrayLike,
    K: ArrayLike,
    *,
    dilation: int = 3,
    radius: int = 3,
    filler: str = "telea",
    diffuse_iterations: int | None = None,
    sharpen: bool = False,
    sharpen_radius: int = 16,
    collision_mask: bool = False,
    padding: str = "zero",
    noise_key: jax.Array | None = None,
) -> tuple[tuple[jax.Array, ...], jax.Array]:
    """The view of one example from the camera moved by ``T_aug`` (T_new_from_old), and the
    host milliseconds Telea took (0 for the diffuse filler).

    Args:
      image: (H, W, C) frame X^t, floats in [0, 1].
      depth: (H, W) its (predicted) depth; stop_gradient'ed here.
      T_aug: (4, 4) maps X^t's camera points to the new camera's.
      K: (3, 3) intrinsics of both views.
      dilation: side of the square kernel of dilate(H') (``holes.dilate``: an even size has
        cv2's anchor, the official 4 reaches two pixels up/left and one down/right).
      radius: Telea's inpainting radius.
      filler: "telea" (OpenCV on the host, via a host callback) or "diffuse" (pure JAX).
      diffuse_iterations: passes of the diffuse filler; default dilation // 2, the fewest that
        reach every H3 pixel.
      sharpen: splat ``sharpen.sharpen_depth(depth, sharpen_radius)`` (the official ``sharp``).
      collision_mask: H' drops the hit pixels next to a collision (``holes.collision_free_hits``).
      padding: what the pixels outside H2 get: "zero" or "gauss" (``holes.gauss_padding`` of
        standard normal noise drawn from ``noise_key``, the official ``--aug-padding gauss``).

    Returns:
      (image, depth, hit, dilated, fill), elapsed_ms:
      image: (H, W, C) X^t_aug: splatted colours on hits, filled H3 pixels, 0 elsewhere.
      depth: (H, W) z of the splatted points in the new camera, 0 where nothing landed.
      hit, dilated, fill: (H, W) 0/1 masks H', H2 = dilate(H'), H3 = H2 - H'.
        (With ``collision_mask`` the depth is 0 outside H' as well.)
      elapsed_ms: () float32.
    """
    if filler not in FILLERS:
        raise ValueError(f"filler {filler!r} is not one of {FILLERS}")
    if padding not in PADDINGS:
        raise ValueError(f"padding {padding!r} is not one of {PADDINGS}")
    if padding == "gauss" and noise_key is None:
        raise ValueError("padding='gauss' needs a noise_key")
    image = jnp.asarray(image)
    depth = jax.lax.stop_gradient(jnp.asarray(depth, image.dtype))
    if sharpen:
        depth = sharpen_depth(depth, sharpen_radius)
    splat, splat_depth, hit = forward_warp(image, depth, T_aug, K)
    if collision_mask:
        hit = collision_free_hits(hit, landing_counts(depth, T_aug, K))
        splat = splat * hit[..., None]
        splat_depth = splat_depth * hit
    hit, dilated, fill = hole_masks(hit, dilation)
    if filler == "telea":
        augmented, elapsed_ms = telea_fill_timed(splat, hit, fill, radius)
    else:
        iterations = max(1, dilation // 2) if diffuse_iterations is None else diffuse_iterations
        augmented = diffuse_fill(splat, hit, fill, iterations)
        elapsed_ms = jnp.zeros((), jnp.float32)
    if padding == "gauss":
        noise = jax.random.normal(noise_key, augmented.shape, augmented.dtype)
        augmented = jnp.where(dilated[..., None] > 0, augmented, gauss_padding(noise))
    return (augmented, splat_depth, hit, dilated, fill), elapsed_ms


def augment_view(
    image: ArrayLike, depth: ArrayLike, T_aug: ArrayLike, K: ArrayLike, **options
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """``augment_view_timed`` without the time: (image, depth, hit, dilated, fill) of the view.

    ``options``: dilation, radius, filler, diffuse_iterations, sharpen, sharpen_radius,
    collision_mask, padding, noise_key, as ``augment_view_timed``.
    """
    views, _ = augment_view_timed(image, depth, T_aug, K, **options)
    return views
