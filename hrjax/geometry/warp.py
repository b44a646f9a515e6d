"""Backward (inverse) warping: synthesise the target view by sampling the reference image."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.geometry.camera import MIN_DEPTH, backproject, project, transform_points


def bilinear_sample(image: ArrayLike, coords: ArrayLike) -> jax.Array:
    """Sample (H, W, C) ``image`` at (..., 2) pixel coordinates (u, v); zeros outside.

    Each of the four neighbours outside the image contributes zero (``grid_sample`` with
    ``padding_mode='zeros'``), so the result fades to zero across the border pixel.
    """
    image = jnp.asarray(image)
    coords = jnp.asarray(coords, dtype=image.dtype)
    H, W, C = image.shape
    u, v = coords[..., 0], coords[..., 1]
    u0 = jnp.floor(u)
    v0 = jnp.floor(v)
    du = u - u0
    dv = v - v0
    flat = image.reshape(H * W, C)
    out = jnp.zeros(u.shape + (C,), image.dtype)
    for corner_v, weight_v in ((v0, 1.0 - dv), (v0 + 1.0, dv)):
        for corner_u, weight_u in ((u0, 1.0 - du), (u0 + 1.0, du)):
            inside = (corner_u >= 0) & (corner_u <= W - 1) & (corner_v >= 0) & (corner_v <= H - 1)
            index = jnp.clip(corner_v, 0, H - 1).astype(jnp.int32) * W + jnp.clip(
                corner_u, 0, W - 1
            ).astype(jnp.int32)
            weight = jnp.where(inside, weight_u * weight_v, 0.0)
            out = out + weight[..., None] * flat[index]
    return out


def inverse_warp(
    ref_image: ArrayLike,
    tgt_depth: ArrayLike,
    T_ref_from_tgt: ArrayLike,
    K: ArrayLike,
    ref_depth: ArrayLike | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array | None]:
    """Synthesise the target view from the reference image.

    Args:
      ref_image: (H, W, C) reference image.
      tgt_depth: (H, W) depth of the target view.
      T_ref_from_tgt: (4, 4) maps target camera points to reference camera points.
      K: (3, 3) intrinsics shared by both views.
      ref_depth: optional (H, W) depth of the reference view, sampled like the image.

    Returns:
      image: (H, W, C) the reference image sampled at the projected target pixels.
      valid: (H, W) 1.0 where the projection lies inside the reference image (u in [0, W-1],
        v in [0, H-1]) and in front of the camera, else 0.0.
      projected_depth: (H, W) z of the target points in the reference camera (D^pro).
      sampled_ref_depth: (H, W) reference depth sampled at the projections (D^warp), or None.
    """
    ref_image = jnp.asarray(ref_image)
    tgt_depth = jnp.asarray(tgt_depth)
    H, W = tgt_depth.shape
    points_ref = transform_points(T_ref_from_tgt, backproject(tgt_depth, K))
    coords, projected_depth = project(points_ref, K)
    u, v = coords[..., 0], coords[..., 1]
    valid = (projected_depth > MIN_DEPTH) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    valid = valid.astype(ref_image.dtype)
    if ref_depth is None:
        image = bilinear_sample(ref_image, coords)
        return image, valid, projected_depth, None
    stacked = jnp.concatenate([ref_image, jnp.asarray(ref_depth, ref_image.dtype)[..., None]], axis=-1)
    sampled = bilinear_sample(stacked, coords)
    return sampled[..., :-1], valid, projected_depth, sampled[..., -1]
