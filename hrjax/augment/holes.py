"""Hole masks of a forward-warped view and the two fillers (design.md 2.3, step 3).

Mask algebra (paper Sec. III-C): H' = hit mask of the splat, H2 = dilate(H') with a square
kernel, H3 = H2 - H'. Only H3 pixels are filled; hit pixels keep their splatted colour exactly;
pixels with H2 = 0 (the interior of large holes) are 0.

Fillers:
  * ``telea``: OpenCV's Telea inpainting on the host (``cv2.inpaint``, uint8, radius 3), through
    a host callback so it runs inside jit, vmap and shard_map.
  * ``diffuse``: pure JAX masked averaging restricted to H3, so the step stays on the accelerator.

Where the fill takes its colours from. The official code inpaints with the large holes present:
``cv2.inpaint(image, H3)`` on the splat, whose large holes are 0. Telea treats every pixel
outside its mask as known, so those zeros are sources too and darken the H3 pixels beside them
(a test measures it). Here Telea's mask is
every hole pixel near H3 (H3 plus the hole pixels within 2 * radius of it), so its sources are
hit pixels only; the values it computes outside H3 are discarded. The diffuse filler likewise
averages over hit and already-filled H3 pixels only.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from hrjax.kernels.host_callback import host_callback, provide


def _window_reduce(x: jax.Array, size: int, op, pad_value) -> jax.Array:
    """``op`` over the ``size`` x ``size`` window around each pixel of the first two axes.

    Separable shifted slices of a padded array: on CPU far faster than reduce_window
    (docs/performance.md).
    """
    r = size // 2
    H, W = x.shape[:2]
    padded = jnp.pad(x, [(r, r), (r, r)] + [(0, 0)] * (x.ndim - 2), constant_values=pad_value)
    rows = functools.reduce(op, [padded[i : i + H] for i in range(size)])
    return functools.reduce(op, [rows[:, j : j + W] for j in range(size)])


def dilate(mask: ArrayLike, size: int) -> jax.Array:
    """(H, W) 0/1 mask -> max over the ``size`` x ``size`` square around each pixel.

    The square of output pixel p spans p - size // 2 .. p + size - 1 - size // 2 on both axes,
    ``cv2.dilate``'s default anchor: centred for odd sizes; an even size reaches one pixel
    further up and left than down and right (4: two up/left, one down/right). Outside the
    image counts as 0, like ``cv2.dilate`` with its default border.
    """
    mask = jnp.asarray(mask)
    if not jnp.issubdtype(mask.dtype, jnp.floating):
        mask = mask.astype(jnp.float32)
    return _window_reduce(mask, size, jnp.maximum, 0.0)


def hole_masks(hit: ArrayLike, dilation: int = 3) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(H, W) hit mask H' -> (H', H2, H3) as float 0/1 masks; H3 = H2 - H' are the pixels to fill."""
    hit = jnp.asarray(hit)
    if not jnp.issubdtype(hit.dtype, jnp.floating):
        hit = hit.astype(jnp.float32)
    dilated = dilate(hit, dilation)
    return hit, dilated, dilated - hit


def collision_free_hits(hit: ArrayLike, counts: ArrayLike) -> jax.Array:
    """The official code's H' of the splat: (H, W) hit mask H and landing counts -> H * P.

    img_aug2 (inverse_warp.py): M = the hit pixels that more than one point reached (the
    C splat's collision flag is 1 for the first point only), M' = dilate(M, 3x3), P = [M' ==
    M]: the pixels next to a collision that did not collide themselves are dropped (the
    colliding pixels keep the z-buffer's winner). Returns float 0/1 (H, W).
    """
    hit = jnp.asarray(hit)
    if not jnp.issubdtype(hit.dtype, jnp.floating):
        hit = hit.astype(jnp.float32)
    collided = jnp.where(jnp.asarray(counts) >= 2, hit, 0.0)
    near_collision = dilate(collided, 3)
    return jnp.where(near_collision == collided, hit, 0.0)


def gauss_padding(noise: ArrayLike) -> jax.Array:
    """Standard normal ``noise`` -> the official ``--aug-padding gauss`` values in [0, 1]:
    ``(clip(noise, -1, 1) + 1) * 255 / 2`` written into a uint8 image (truncated), / 255."""
    noise = jnp.asarray(noise)
    return jnp.floor((jnp.clip(noise, -1.0, 1.0) + 1.0) * 255.0 / 2.0) / 255.0


def compose_fill(image: ArrayLike, hit: ArrayLike, fill: ArrayLike, filled: ArrayLike) -> jax.Array:
    """Hit pixels from ``image``, H3 pixels from ``filled``, 0 elsewhere; (H, W, C)."""
    image = jnp.asarray(image)
    hit = jnp.asarray(hit)[..., None] > 0
    fill = jnp.asarray(fill)[..., None] > 0
    return jnp.where(hit, image, jnp.where(fill, jnp.asarray(filled, image.dtype), 0.0))


def _box_sum3(x: jax.Array) -> jax.Array:
    """3x3 sum over the first two (spatial) axes, zero outside the image."""
    return _window_reduce(x, 3, jnp.add, 0.0)


def diffuse_fill(image: ArrayLike, hit: ArrayLike, fill: ArrayLike, iterations: int = 1) -> jax.Array:
    """Fill the H3 pixels of (H, W, C) ``image`` by iterated 3x3 means over known pixels.

    Known pixels start as the hits. Each iteration every H3 pixel with a known neighbour takes
    the mean of the known pixels of its 3x3 window and becomes known: the first iterations peel
    the holes from their rim inwards, later ones smooth the fill (Jacobi steps towards the
    harmonic interpolant of the hit colours). Pixels outside H' and H3 never act as sources, so the
    zeros of large holes do not bleed in. Every H3 pixel lies within dilation // 2 pixels of a
    hit along H2, so ``iterations >= dilation // 2`` reaches all of them. More iterations cost
    one 3x3 pass each and did not lower the error on the synthetic street (tests), hence the
    default of ``augment_view``: exactly dilation // 2.

    Returns the (H, W, C) image: hits unchanged, H3 filled, 0 elsewhere.
    """
    image = jnp.asarray(image)
    hit = jnp.asarray(hit, image.dtype)
    fill = jnp.asarray(fill, image.dtype)

    def step(_, carry):
        value, known = carry
        numerator = _box_sum3(value * known[..., None])
        count = _box_sum3(known)
        update = (fill > 0) & (count > 0)
        mean = numerator / jnp.maximum(count, 1.0)[..., None]
        value = jnp.where(update[..., None], mean, value)
        return value, jnp.where(update, 1.0, known).astype(image.dtype)

    value, _ = jax.lax.fori_loop(0, iterations, step, (image * hit[..., None], hit))
    return compose_fill(image, hit, fill, value)


def telea_mask(hit: np.ndarray, fill: np.ndarray, radius: int) -> np.ndarray:
    """uint8 mask handed to ``cv2.inpaint``: the hole pixels within 2 * radius of an H3 pixel.

    Masking these (not only H3) keeps the zeros of large holes out of Telea's sources; hole
    pixels farther away can influence no H3 pixel and stay outside the mask, which saves work.
    """
    holes = (hit <= 0).astype(np.uint8)
    reach = 2 * (2 * radius) + 1
    near = cv2.dilate((fill > 0).astype(np.uint8), np.ones((reach, reach), np.uint8))
    return holes & near


def telea_inpaint_host(
    image: np.ndarray, hit: np.ndarray, fill: np.ndarray, radius: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """NumPy/OpenCV: Telea-inpaint (..., H, W, C) float images in [0, 1]; any leading dimensions.

    Returns the inpainted colours (..., H, W, C) float32 (uint8 / 255; only the H3 pixels are
    meant to be used) and the host wall time of each example in milliseconds (...,) float32.
    """
    image = np.asarray(image, np.float32)
    hit = np.asarray(hit)
    fill = np.asarray(fill)
    lead = image.shape[:-3]
    H, W, C = image.shape[-3:]
    images = image.reshape((-1, H, W, C))
    hits = hit.reshape((-1, H, W))
    fills = fill.reshape((-1, H, W))
    out = np.empty_like(images)
    times_ms = np.empty((images.shape[0],), np.float32)
    for i in range(images.shape[0]):
        start = time.perf_counter()
        quantised = np.round(np.clip(images[i], 0.0, 1.0) * 255.0).astype(np.uint8)
        if fills[i].any():
            mask = telea_mask(hits[i], fills[i], radius)
            if C in (1, 3):
                painted = cv2.inpaint(quantised, mask, radius, cv2.INPAINT_TELEA).reshape(H, W, C)
            else:  # cv2 takes 1- or 3-channel uint8: paint channel by channel
                painted = np.stack(
                    [cv2.inpaint(np.ascontiguousarray(quantised[..., c]), mask, radius, cv2.INPAINT_TELEA)
                     for c in range(C)],
                    axis=-1,
                )
        else:
            painted = quantised
        out[i] = painted.astype(np.float32) / 255.0
        times_ms[i] = (time.perf_counter() - start) * 1e3
    return out.reshape(lead + (H, W, C)), times_ms.reshape(lead)


@functools.cache
def _telea_host(radius: int):
    # One host function per radius: host_callback keeps one trampoline per function and names
    # it, so a cached train step finds the same function in the next process.
    def host(image, hit, fill):
        return telea_inpaint_host(image, hit, fill, radius)

    return host


TELEA_HOST_NAME = "hrjax.augment.telea_inpaint_host"
# A step loaded from hrjax.trace_cache finds the function by its name. Called positionally, as
# telea_fill does: functools.cache keys radius=3 apart from 3, and one name is one function.
provide(TELEA_HOST_NAME, lambda radius: _telea_host(radius))


class TeleaFill(NamedTuple):
    image: jax.Array  # (H, W, C) hits unchanged, H3 Telea-filled, 0 elsewhere
    telea_ms: jax.Array  # () float32 host milliseconds of the inpainting, no gradient


def telea_fill(image: ArrayLike, hit: ArrayLike, fill: ArrayLike, radius: int = 3) -> TeleaFill:
    """Telea fill of one (H, W, C) image inside JAX, and the host time it took.

    A host callback (``hrjax.kernels.host_callback``: ``jax.pure_callback`` except on CPU, where
    pure_callback deadlocks a program on several devices) with ``vmap_method="broadcast_all"``:
    under vmap the host gets the whole batch in one call, and under shard_map each shard calls
    it on its own examples. The inputs are stop_gradient'ed (the fill carries no gradient); hit
    pixels keep their float colours exactly, only H3 pixels take the uint8 Telea values.
    """
    image = jax.lax.stop_gradient(jnp.asarray(image))
    hit = jax.lax.stop_gradient(jnp.asarray(hit, image.dtype))
    fill = jax.lax.stop_gradient(jnp.asarray(fill, image.dtype))
    shapes = (
        jax.ShapeDtypeStruct(image.shape, jnp.float32),
        jax.ShapeDtypeStruct((), jnp.float32),
    )
    painted, elapsed_ms = host_callback(_telea_host(radius), shapes, image, hit, fill,
                                        name=f"{TELEA_HOST_NAME}(radius={radius})")
    filled = compose_fill(image, hit, fill, painted.astype(image.dtype))
    return TeleaFill(filled, jax.lax.stop_gradient(elapsed_ms))


telea_fill_timed = telea_fill  # the old name: it returned the same (image, milliseconds) pair
