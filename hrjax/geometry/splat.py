"""Forward warping: splat every pixel into a new camera with a z-buffer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.geometry.camera import MIN_DEPTH, backproject, project, transform_points


def forward_warp(
    image: ArrayLike, depth: ArrayLike, T_new_from_old: ArrayLike, K: ArrayLike
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Render (H, W, C) ``image`` with (H, W) ``depth`` from a camera moved by ``T_new_from_old``.

    Every source pixel goes to the nearest target pixel. On collisions the smallest depth wins,
    and among equal depths the smallest source index (row-major), so the result is
    deterministic. Points behind the camera or landing outside the image are dropped.

    Returns:
      image: (H, W, C) splatted colours, 0 at holes.
      depth: (H, W) z in the new camera of the winning point, 0 at holes.
      hit_mask: (H, W) 1.0 where some pixel landed, else 0.0.
    """
    image = jnp.asarray(image)
    depth = jnp.asarray(depth, image.dtype)
    H, W, C = image.shape
    n = H * W
    points = transform_points(T_new_from_old, backproject(depth, K))
    coords, z = project(points, K)
    u = jnp.round(coords[..., 0])
    v = jnp.round(coords[..., 1])
    keep = (z > MIN_DEPTH) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    target = jnp.where(keep, v.astype(jnp.int32) * W + u.astype(jnp.int32), n).reshape(n)
    z_flat = z.reshape(n)
    zbuf = jnp.full((n,), jnp.inf, image.dtype).at[target].min(z_flat, mode="drop")
    winner = (target < n) & (z_flat == zbuf[jnp.minimum(target, n - 1)])
    source = jnp.full((n,), n, jnp.int32).at[jnp.where(winner, target, n)].min(
        jnp.arange(n, dtype=jnp.int32), mode="drop"
    )
    hit = source < n
    colours = image.reshape(n, C)[jnp.minimum(source, n - 1)]
    out_image = jnp.where(hit[:, None], colours, 0.0).reshape(H, W, C)
    out_depth = jnp.where(hit, zbuf, 0.0).reshape(H, W)
    return out_image, out_depth, hit.astype(image.dtype).reshape(H, W)
