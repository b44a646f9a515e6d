"""Pinhole camera: back-projection, projection and intrinsics for resized images.

Pixel (u, v) = (column, row) and the centre of pixel (u, v) sits at coordinate (u, v) (OpenCV
and KITTI convention). The arithmetic is written out per coordinate rather than as per-pixel
3x3 matrix products, which XLA's CPU backend runs several times slower.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from hrjax import kernels
from hrjax.jax_util import jax_values
from hrjax.kernels import dispatch

# Points closer than this (in depth units) count as behind the camera.
MIN_DEPTH = 1e-3


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> tuple[jax.Array, jax.Array]:
    """Pixel-centre coordinates ``(u, v)``, each (H, W)."""
    u = jnp.broadcast_to(jnp.arange(width, dtype=dtype)[None, :], (height, width))
    v = jnp.broadcast_to(jnp.arange(height, dtype=dtype)[:, None], (height, width))
    return u, v


def backproject(depth: ArrayLike, K: ArrayLike) -> jax.Array:
    """(H, W) depth and (3, 3) intrinsics -> (H, W, 3) camera points ``depth * K^-1 [u, v, 1]``."""
    return jnp.stack(backproject_xyz(depth, K), axis=-1)


def project(points: ArrayLike, K: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """(..., 3) camera points -> pixel coordinates (..., 2) as (u, v), and depth z (...).

    Points with z below ``MIN_DEPTH`` are projected as if at ``MIN_DEPTH`` (finite output); callers
    decide validity from the returned z.
    """
    points = jnp.asarray(points)
    u, v, z = project_xyz(points[..., 0], points[..., 1], points[..., 2], K)
    return jnp.stack([u, v], axis=-1), z


def transform_points(T_b_from_a: ArrayLike, points_a: ArrayLike) -> jax.Array:
    """(4, 4) transform applied to (..., 3) points, written out per coordinate."""
    p = jnp.asarray(points_a)
    return jnp.stack(transform_xyz(T_b_from_a, p[..., 0], p[..., 1], p[..., 2]), axis=-1)


# The kernels below keep x, y, z (and u, v) as separate arrays: XLA's CPU backend is several
# times slower on arrays with a minor axis of size 3 than on the same arithmetic written out.


def backproject_xyz(depth: ArrayLike, K: ArrayLike) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(H, W) depth -> camera coordinates ``(x, y, z)``, each (H, W)."""
    depth = jnp.asarray(depth)
    K = jnp.asarray(K, dtype=depth.dtype)
    u, v = pixel_grid(*depth.shape, dtype=depth.dtype)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y_n = (v - cy) / fy
    x_n = (u - cx - s * y_n) / fx
    return x_n * depth, y_n * depth, depth


def transform_xyz(
    T_b_from_a: ArrayLike, x: ArrayLike, y: ArrayLike, z: ArrayLike
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(4, 4) transform applied to points given as three coordinate arrays of one shape."""
    T = jnp.asarray(T_b_from_a)
    return tuple(T[i, 0] * x + T[i, 1] * y + T[i, 2] * z + T[i, 3] for i in range(3))


def project_xyz(
    x: ArrayLike, y: ArrayLike, z: ArrayLike, K: ArrayLike
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Camera coordinates -> ``(u, v, z)``; z below ``MIN_DEPTH`` projects as if at ``MIN_DEPTH``."""
    z = jnp.asarray(z)
    K = jnp.asarray(K, dtype=z.dtype)
    inv_z = 1.0 / jnp.maximum(z, MIN_DEPTH)
    x_n = x * inv_z
    y_n = y * inv_z
    u = K[0, 0] * x_n + K[0, 1] * y_n + K[0, 2]
    v = K[1, 1] * y_n + K[1, 2]
    return u, v, z


def _reproject_xla(depth, T_b_from_a, K):
    return project_xyz(*transform_xyz(T_b_from_a, *backproject_xyz(depth, K)), K)


def _reproject_vjp_xla(depth, T_b_from_a, K, cotangent):
    return jax.vjp(_reproject_xla, depth, T_b_from_a, K)[1](cotangent)


def _reproject_vjp_kernels(depth, T_b_from_a, K, cotangent):
    return kernels.ops.reproject_grad(depth, T_b_from_a, K, *cotangent)


# Only where the kernels are used: elsewhere plain autodiff of _reproject_xla, which keeps its
# intermediates instead of recomputing the forward pass.
_reproject_kernels = dispatch.custom_vjp_op(
    kernels.ops.reproject, _reproject_xla, _reproject_vjp_kernels, _reproject_vjp_xla
)


def reproject(
    depth: ArrayLike, T_b_from_a: ArrayLike, K: ArrayLike, *, implementation: str | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Where each pixel of camera a lands in camera b: (H, W) depth, (4, 4), (3, 3) -> u, v, z.

    ``project_xyz(*transform_xyz(T_b_from_a, *backproject_xyz(depth, K)), K)``, each (H, W).
    Differentiable in all three inputs. ``implementation``: None (on CPU a C++ kernel and its
    VJP, ``hrjax.kernels``), "xla" (the composition above) or "cpu_kernels"; they agree to
    float rounding. XLA's CPU backend recomputes a pose built in the same program (its sine and
    cosine) per pixel and reduces the pose's gradient in separate passes; the kernel does not.
    """
    depth = jnp.asarray(depth)
    T_b_from_a = jnp.asarray(T_b_from_a, depth.dtype)
    K = jnp.asarray(K, depth.dtype)
    if depth.ndim != 2 or T_b_from_a.shape != (4, 4) or K.shape != (3, 3):
        raise ValueError(
            "reproject: expected depth (H, W), T_b_from_a (4, 4) and K (3, 3), got "
            f"{depth.shape}, {T_b_from_a.shape} and {K.shape} (use jax.vmap for batches)"
        )
    if kernels.use_cpu_kernels(implementation, depth.dtype):
        return _reproject_kernels(*jax_values(depth, T_b_from_a, K))
    return _reproject_xla(depth, T_b_from_a, K)


def scale_intrinsics(K: ArrayLike, scale_x: float, scale_y: float):
    """Intrinsics of an image resized by (scale_x, scale_y) = (new_w / old_w, new_h / old_h).

    With pixel centres at integer coordinates, a resize maps u to (u + 0.5) * s - 0.5, so
    c' = (c + 0.5) * s - 0.5 and f' = f * s. (Monodepth2 scales c by s, which is off by
    (s - 1) / 2 pixels.) K may be (..., 3, 3); works on NumPy and JAX arrays alike and keeps the
    input's type.
    """
    xp = jnp if isinstance(K, jax.Array) else np
    K = xp.asarray(K)
    S = xp.asarray([[scale_x, 0.0, 0.0], [0.0, scale_y, 0.0], [0.0, 0.0, 1.0]], dtype=K.dtype)
    offset = xp.asarray(
        [[0.0, 0.0, 0.5 * (scale_x - 1.0)], [0.0, 0.0, 0.5 * (scale_y - 1.0)], [0.0, 0.0, 0.0]],
        dtype=K.dtype,
    )
    return S @ K + offset * K[..., 2:3, 2:3]
