"""Forward warping: splat every pixel into a new camera with a z-buffer.

The z-buffer is two scatter-mins over one flat buffer: the first finds the smallest depth per
target pixel, the second the smallest source index among the points that reached it. Both are
exact (a min does not depend on the order of the updates), so the result is deterministic on
every backend and ties in depth go to the smallest source index (row-major). A single
scatter-min over a packed (depth, index) key would need 31 + 18 bits, i.e. int64 (x64 mode);
in int32 the depth would have to be quantised to ~13 bits, and ties of the quantised depth
would then be broken by the index instead of the depth. A lexicographic ``lax.sort`` is exact
too but several times slower on CPU (see benchmarks/bench_warp.py).

Under ``jax.vmap`` the scatter runs once over the flattened batch (``custom_vmap``) instead of
as a batched scatter, which XLA's CPU backend executes much more slowly. On CPU the z-buffer is
a C++ loop over the points in source order (``hrjax.kernels``): the first point of the smallest
depth wins, which is the same rule. The loop projects the points itself; its projection agrees
with XLA's to float rounding, so a point within rounding of a half-pixel boundary can land on
the neighbouring pixel on one implementation and not the other.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import custom_batching
from jax.typing import ArrayLike

from hrjax import kernels
from hrjax.geometry.camera import MIN_DEPTH, reproject
from hrjax.kernels import dispatch


def _splat_targets(depth, T_new_from_old, K):
    """Per example: flat target pixel of every source pixel (n = H*W where dropped) and its z."""
    H, W = depth.shape
    n = H * W
    u, v, z = reproject(depth, T_new_from_old, K, implementation="xla")
    # Under jit XLA may recompute the projection in each fusion that reads it, and the copies
    # can round differently. So one array holds every point's row, column and depth, and the
    # drop test, the pixel and the depth are all computed from it by exact operations: a point is
    # scattered to, and compared at, one pixel, with one depth. (The rounding is applied to the
    # whole array: XLA would rewrite a slice of the stack back into u and v.)
    q = jnp.stack([v.reshape(n), u.reshape(n), z.reshape(n)], axis=-1)
    q = jnp.where(jnp.arange(3) < 2, jnp.round(q), q)
    high = jnp.array([H - 1, W - 1], q.dtype)
    inside = (q[:, :2] >= 0) & (q[:, :2] <= high)
    keep = (q[:, 2] > MIN_DEPTH) & inside[:, 0] & inside[:, 1]
    # Clip before the integer conversion so huge coordinates (z near 0) stay well defined.
    rc = jnp.clip(q[:, :2], 0, high).astype(jnp.int32)
    return jnp.where(keep, rc[:, 0] * W + rc[:, 1], n), q[:, 2]


def _zbuffer_xla(target: jax.Array, z: jax.Array):
    """(B, n) targets (n = dropped) and depths -> winning source (n at holes), depth (inf)."""
    B, n = target.shape
    offset = (jnp.arange(B, dtype=jnp.int32) * n)[:, None]
    flat_target = jnp.where(target < n, target + offset, B * n).reshape(B * n)
    z = z.reshape(B * n)
    zbuf = jnp.full((B * n,), jnp.inf, z.dtype).at[flat_target].min(z, mode="drop")
    winner = (flat_target < B * n) & (z == zbuf[jnp.minimum(flat_target, B * n - 1)])
    source_index = jnp.tile(jnp.arange(n, dtype=jnp.int32), B)
    # The same indices as the first scatter (the losers scatter the neutral n): each point goes
    # to the one pixel it was compared at.
    source = (
        jnp.full((B * n,), n, jnp.int32)
        .at[flat_target]
        .min(jnp.where(winner, source_index, n), mode="drop")
    )
    return source.reshape(B, n), zbuf.reshape(B, n)


def _zbuffer_xla_batched(depth, T_new_from_old, K):
    return _zbuffer_xla(*jax.vmap(_splat_targets)(depth, T_new_from_old, K))


def _zbuffer_batched(
    depth: jax.Array, T_new_from_old: jax.Array, K: jax.Array, use_kernels: bool = False
):
    """(B, H, W) depth, (B, 4, 4), (B, 3, 3) -> per-pixel winning source index (B, H*W), n at
    holes, and the winning depth (B, H*W), inf at holes. One flat scatter over the batch, or on
    CPU one C++ loop that also projects the points (``hrjax.kernels``) when ``use_kernels``."""
    return dispatch.on_cpu(kernels.ops.splat_zbuffer, _zbuffer_xla_batched, use_kernels)(depth, T_new_from_old, K)


@functools.cache
def _zbuffer_fn(use_kernels: bool):
    """The per-example z-buffer, batched under ``jax.vmap`` as one flat call (``custom_vmap``)."""

    @custom_batching.custom_vmap
    def zbuffer(depth, T_new_from_old, K):
        source, zbuf = _zbuffer_batched(depth[None], T_new_from_old[None], K[None], use_kernels)
        return source[0], zbuf[0]

    @zbuffer.def_vmap
    def zbuffer_vmap(axis_size, in_batched, depth, T_new_from_old, K):
        args = [
            x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
            for x, batched in zip((depth, T_new_from_old, K), in_batched)
        ]
        return _zbuffer_batched(*args, use_kernels), (True, True)

    return zbuffer


def forward_warp(
    image: ArrayLike,
    depth: ArrayLike,
    T_new_from_old: ArrayLike,
    K: ArrayLike,
    *,
    implementation: str | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Render (H, W, C) ``image`` with (H, W) ``depth`` from a camera moved by ``T_new_from_old``.

    Every source pixel goes to the nearest target pixel (coordinates rounded half to even).
    On collisions the smallest depth in the new camera wins, and among equal depths the
    smallest source index (row-major), so the result is deterministic. Points with
    z <= MIN_DEPTH or landing outside the image are dropped, never clamped onto the border.
    Gradients flow to ``image`` only (the z-buffer is piecewise constant in depth and pose).
    ``implementation``: None, "xla" or "cpu_kernels" (the z-buffer as a C++ loop on CPU), see
    ``hrjax.kernels``; all pick the same winners (up to float rounding of the projection).

    Returns:
      image: (H, W, C) splatted colours, 0 at holes.
      depth: (H, W) z in the new camera of the winning point, 0 at holes.
      hit_mask: (H, W) 1.0 where some pixel landed, else 0.0.
    """
    image = jnp.asarray(image)
    H, W, C = image.shape
    n = H * W
    depth = jax.lax.stop_gradient(jnp.asarray(depth, image.dtype))
    T = jax.lax.stop_gradient(jnp.asarray(T_new_from_old, image.dtype))
    K = jax.lax.stop_gradient(jnp.asarray(K, image.dtype))
    use_kernels = kernels.use_cpu_kernels(implementation, depth.dtype)
    source, zbuf = _zbuffer_fn(use_kernels)(depth, T, K)
    hit = source < n
    colours = image.reshape(n, C)[jnp.minimum(source, n - 1)]
    out_image = jnp.where(hit[:, None], colours, 0.0).reshape(H, W, C)
    out_depth = jnp.where(hit, zbuf, 0.0).reshape(H, W)
    return out_image, out_depth, hit.astype(image.dtype).reshape(H, W)


def landing_counts(depth: ArrayLike, T_new_from_old: ArrayLike, K: ArrayLike) -> jax.Array:
    """(H, W) int32: how many pixels of (H, W) ``depth`` land on each pixel of the new camera.

    The landing rule of ``forward_warp`` (nearest pixel; points behind the camera or outside the
    image dropped), by XLA's projection: a point within float rounding of a half-pixel boundary
    may be counted at the neighbour of the pixel the CPU z-buffer kernel gives it. A count of 2
    or more is a collision the z-buffer resolved. No gradient.
    """
    depth = jax.lax.stop_gradient(jnp.asarray(depth))
    T = jax.lax.stop_gradient(jnp.asarray(T_new_from_old, depth.dtype))
    K = jax.lax.stop_gradient(jnp.asarray(K, depth.dtype))
    H, W = depth.shape
    target, _ = _splat_targets(depth, T, K)
    counts = jnp.zeros((H * W + 1,), jnp.int32).at[target].add(1)
    return counts[: H * W].reshape(H, W)
