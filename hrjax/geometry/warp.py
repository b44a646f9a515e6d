"""Backward (inverse) warping: synthesise the target view by sampling the reference image.

Bilinear sampling has a custom VJP. Autodiff of the gather-based sampler would transpose every
gather into a scatter-add over all channels of every sampled image (the reference image, which
training never differentiates, included) and route the coordinate gradient through the four
weights. The custom rule computes the coordinate cotangent directly from the four gathered
neighbours and gives each sampled image its own scatter-add, which XLA drops under ``jit`` when
that image's gradient is not used. Values and gradients are those of plain autodiff (tested).

On CPU the sampler and its two backward parts run as C++ kernels (``hrjax.kernels``) unless
``implementation="xla"``: XLA's CPU gathers and scatters cost about 1 ns per element.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax import kernels
from hrjax.geometry.camera import MIN_DEPTH, reproject
from hrjax.jax_util import jax_values
from hrjax.kernels import dispatch

# Slack (pixels) of the validity test at the image border: float32 round-off of the
# back-projection / projection round trip moves border pixels of an identity warp by ~1e-6 px.
BORDER_TOLERANCE = 1e-3


def _windows(u: jax.Array, v: jax.Array, height: int, width: int):
    """Start (row, col) of each 2x2 neighbour window in the image padded by one zero pixel per side,
    the offsets (du, dv) of the coordinate in its window, and the support mask.

    A coordinate has non-zero neighbours only in its support -1 <= u < W, -1 <= v < H; there the
    window lies inside the padded image, whose zero border is the zero padding of the sampler.
    Outside the support the window is clipped into range and its weights are zeroed.

    The window and the weights must agree to the pixel. Under ``jit`` XLA may recompute u and v
    (the reprojection) in every fusion that reads them, and two copies can round differently
    (FMA contraction): u = 279.99997 where the weights are computed and 280.0 where the window
    is gathered would weight the window at column 280 as if it started at 279, one pixel off.
    So the window starts, the offsets and the mask are all computed from one (N, 2) array of
    coordinates, by exact operations (floor, clip, compare, subtract) applied to the whole array
    (XLA would rewrite a slice of the stack back into u or v); the offsets are measured from the
    same floored corner that the window starts are converted from, and clamped into [0, 1].
    Should the coordinates still be recomputed for the offsets, on the other side of an integer
    k, the window is then the one at k or k - 1 and the clamped offset 0 or 1 weights its
    column k fully: the exact value up to float rounding. The mask can only disagree where the
    interpolant is zero up to rounding (it fades to zero at u = -1 and u = W). Wherever nothing
    is recomputed the offsets are u - floor(u), v - floor(v).
    """
    vu = jnp.stack([v.reshape(-1), u.reshape(-1)], axis=-1)
    high = jnp.array([height - 1, width - 1], vu.dtype)
    corner = jnp.clip(jnp.floor(vu), -1, high)  # the window's top-left neighbour (integer-valued)
    starts = corner.astype(jnp.int32) + 1
    offsets = jnp.clip(vu - corner, 0.0, 1.0)
    inside = (vu >= -1) & (vu < high + 1)
    in_support = (inside[:, 0] & inside[:, 1]).reshape(u.shape)
    return offsets[:, 1].reshape(u.shape), offsets[:, 0].reshape(v.shape), starts, in_support


_WINDOW_GATHER = jax.lax.GatherDimensionNumbers(
    offset_dims=(1, 2, 3), collapsed_slice_dims=(), start_index_map=(0, 1)
)
_WINDOW_SCATTER = jax.lax.ScatterDimensionNumbers(
    update_window_dims=(1, 2, 3), inserted_window_dims=(), scatter_dims_to_operand_dims=(0, 1)
)


def _gather_windows(image: jax.Array, starts: jax.Array) -> jax.Array:
    """(H, W, C) image, (N, 2) window starts -> (N, 2, 2, C) neighbour windows."""
    C = image.shape[-1]
    padded = jnp.pad(image, ((1, 1), (1, 1), (0, 0)))
    return jax.lax.gather(
        padded, starts, _WINDOW_GATHER, slice_sizes=(2, 2, C),
        mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )


def _lerp2(du: jax.Array, dv: jax.Array, in_support: jax.Array, windows: jax.Array) -> jax.Array:
    """Bilinear interpolation in the (N, 2, 2, C) windows -> (..., C)."""
    shape = du.shape + windows.shape[-1:]
    c00, c01, c10, c11 = (windows[:, i, j].reshape(shape) for i in (0, 1) for j in (0, 1))
    a = du[..., None]
    top = c00 + a * (c01 - c00)
    bottom = c10 + a * (c11 - c10)
    out = top + dv[..., None] * (bottom - top)
    return jnp.where(in_support[..., None], out, 0.0)


def _sample_many_impl(images, u, v):
    H, W, _ = images[0].shape
    du, dv, starts, in_support = _windows(u, v, H, W)
    windows = [_gather_windows(image, starts) for image in images]
    outputs = tuple(_lerp2(du, dv, in_support, w) for w in windows)
    return outputs, (du, dv, starts, in_support, windows)


def _channel_sum(x: jax.Array) -> jax.Array:
    # Written out: XLA's CPU backend reduces small minor axes slowly.
    total = x[..., 0]
    for c in range(1, x.shape[-1]):
        total = total + x[..., c]
    return total


def _sample_backward_xla(images, u, v, cotangents):
    _, (du, dv, starts, in_support, windows) = _sample_many_impl(images, u, v)
    a = du[..., None]
    b = dv[..., None]
    g_u = jnp.zeros_like(du)
    g_v = jnp.zeros_like(dv)
    g_images = []
    for window, ct, image in zip(windows, cotangents, images):
        H, W, C = image.shape
        ct = jnp.where(in_support[..., None], ct, 0.0)
        c00, c01, c10, c11 = (window[:, i, j].reshape(ct.shape) for i in (0, 1) for j in (0, 1))
        g_u = g_u + _channel_sum(ct * ((1.0 - b) * (c01 - c00) + b * (c11 - c10)))
        g_v = g_v + _channel_sum(ct * ((1.0 - a) * (c10 - c00) + a * (c11 - c01)))
        # The transpose of the window gather: one scatter-add of 2x2 windows of weighted cotangents.
        top = jnp.stack([(1.0 - a) * (1.0 - b) * ct, a * (1.0 - b) * ct], axis=-2)
        bottom = jnp.stack([(1.0 - a) * b * ct, a * b * ct], axis=-2)
        updates = jnp.stack([top, bottom], axis=-3).reshape(-1, 2, 2, C)
        g_padded = jax.lax.scatter_add(
            jnp.zeros((H + 2, W + 2, C), ct.dtype), starts, updates, _WINDOW_SCATTER,
            mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
        )
        g_images.append(g_padded[1:-1, 1:-1])
    return tuple(g_images), g_u, g_v


def _sample_forward_kernels(images, u, v):
    flat_u, flat_v = u.reshape(-1), v.reshape(-1)
    samples = kernels.ops.bilinear_forward(images, flat_u, flat_v)
    return tuple(s.reshape(u.shape + im.shape[-1:]) for s, im in zip(samples, images))


def _sample_backward_kernels(images, u, v, cotangents):
    flat_u, flat_v = u.reshape(-1), v.reshape(-1)
    cotangents = [ct.reshape(-1, im.shape[-1]) for ct, im in zip(cotangents, images)]
    g_u, g_v = kernels.ops.bilinear_backward_coords(images, flat_u, flat_v, cotangents)
    # A separate call per image: XLA drops it when that image's gradient is unused.
    g_images = tuple(
        kernels.ops.bilinear_backward_image(flat_u, flat_v, ct, im.shape)
        for ct, im in zip(cotangents, images)
    )
    return g_images, g_u.reshape(u.shape), g_v.reshape(v.shape)


def _sample_forward_xla(images, u, v):
    return _sample_many_impl(images, u, v)[0]


@functools.cache
def _sample_many(use_kernels: bool) -> Callable:
    """``(images, u, v) -> samples``: bilinearly sample each (H, W, C_i) image of the tuple
    ``images`` at pixel coordinates ``u``, ``v``, with the custom VJP above.

    ``use_kernels``: call the C++ kernels when this lowers for CPU (``hrjax.kernels``). The
    images are the residuals: re-gathering the windows in the backward pass is cheaper than
    writing four neighbours per pixel to memory and reading them back.
    """
    return dispatch.custom_vjp_op(_sample_forward_kernels, _sample_forward_xla,
                                  _sample_backward_kernels, _sample_backward_xla, use_kernels)


def bilinear_sample(
    image: ArrayLike, coords: ArrayLike, *, implementation: str | None = None
) -> jax.Array:
    """Sample (H, W, C) ``image`` at (..., 2) pixel coordinates (u, v); zeros outside.

    Each of the four neighbours outside the image contributes zero (``grid_sample`` with
    ``padding_mode='zeros'``), so the result fades to zero across the border pixel.
    Differentiable in the image and the coordinates (piecewise linear: the coordinate
    derivative at an integer coordinate is the one-sided one from the right).
    ``implementation``: None, "xla" or "cpu_kernels", see ``hrjax.kernels``.
    """
    image = jnp.asarray(image)
    coords = jnp.asarray(coords, dtype=image.dtype)
    use_kernels = kernels.use_cpu_kernels(implementation, image.dtype)
    return _sample_many(use_kernels)(jax_values(image), coords[..., 0], coords[..., 1])[0]


def inverse_warp(
    ref_image: ArrayLike,
    tgt_depth: ArrayLike,
    T_ref_from_tgt: ArrayLike,
    K: ArrayLike,
    ref_depth: ArrayLike | None = None,
    *,
    implementation: str | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array | None]:
    """Synthesise the target view from the reference image.

    Args:
      ref_image: (H, W, C) reference image.
      tgt_depth: (H, W) depth of the target view.
      T_ref_from_tgt: (4, 4) maps target camera points to reference camera points.
      K: (3, 3) intrinsics shared by both views.
      ref_depth: optional (H, W) depth of the reference view, sampled like the image.
      implementation: None (C++ kernels on CPU when they build), "xla" (pure JAX) or
        "cpu_kernels"; see ``hrjax.kernels``. Values and gradients agree to float rounding.

    Returns:
      image: (H, W, C) the reference image sampled at the projected target pixels (pixel
        coordinates, no half-pixel offset; zero-padded outside the image).
      valid: (H, W) 1.0 where the projection lies inside the reference image (u in [0, W-1],
        v in [0, H-1], up to ``BORDER_TOLERANCE`` px of round-off) and in front of the camera
        (z > MIN_DEPTH), else 0.0.
      projected_depth: (H, W) z of the target points in the reference camera (D^pro).
      sampled_ref_depth: (H, W) reference depth sampled at the projections (D^warp), or None.
    """
    ref_image = jnp.asarray(ref_image)
    tgt_depth = jnp.asarray(tgt_depth, ref_image.dtype)
    H, W = tgt_depth.shape
    T = jnp.asarray(T_ref_from_tgt, ref_image.dtype)
    K = jnp.asarray(K, ref_image.dtype)
    u, v, projected_depth = reproject(tgt_depth, T, K, implementation=implementation)
    tol = BORDER_TOLERANCE
    valid = (
        (projected_depth > MIN_DEPTH)
        & (u >= -tol) & (u <= W - 1 + tol) & (v >= -tol) & (v <= H - 1 + tol)
    )
    valid = valid.astype(ref_image.dtype)
    use_kernels = kernels.use_cpu_kernels(implementation, ref_image.dtype)
    if ref_depth is None:
        (image,) = _sample_many(use_kernels)(jax_values(ref_image), u, v)
        return image, valid, projected_depth, None
    ref_depth = jnp.asarray(ref_depth, ref_image.dtype)
    image, sampled = _sample_many(use_kernels)(jax_values(ref_image, ref_depth[..., None]), u, v)
    return image, valid, projected_depth, sampled[..., 0]
