"""Per-pixel and per-example losses of the method (DESIGN 2.2): photometric, geometry, smoothness.

Every function works on one example and broadcasts over leading batch dimensions where its
docstring says so; ``pair_losses`` is per example (vmap it over the batch).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax import kernels
from hrjax.errors import HrjaxError
from hrjax.geometry import inverse_warp
from hrjax.jax_util import jax_values

# SSIM stabilisers for images in [0, 1] (Wang et al. 2004 with L = 1; Monodepth2, SC-SfMLearner).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2

SMOOTHNESS_NORMALIZATIONS = ("max", "min")


def box_mean_3x3(x: ArrayLike) -> jax.Array:
    """(..., H, W, C) -> (..., H, W, C) 3x3 window means, reflect padding (ReflectionPad2d(1))."""
    x = jnp.asarray(x)
    lead = x.ndim - 3
    padded = jnp.pad(x, [(0, 0)] * lead + [(1, 1), (1, 1), (0, 0)], mode="reflect")
    # One reduce_window compiles several times faster under grad than nine shifted slices; its
    # init must be a Python scalar (an array init makes JAX miss the differentiable add-monoid).
    total = jax.lax.reduce_window(
        padded, 0.0, jax.lax.add, (1,) * lead + (3, 3, 1), (1,) * x.ndim, "VALID"
    )
    return total / 9.0


def ssim(a: ArrayLike, b: ArrayLike) -> jax.Array:
    """(..., H, W, C) x2 -> (..., H, W, C) SSIM map with 3x3 box statistics and reflect padding."""
    a = jnp.asarray(a)
    b = jnp.asarray(b, a.dtype)
    C = a.shape[-1]
    # b's own statistics in a window of their own: where b is shared by many a (the target
    # image across levels and scales under vmap), they are computed once and not differentiated.
    stats_a = box_mean_3x3(jnp.concatenate([a, a * a, a * b], axis=-1))
    stats_b = box_mean_3x3(jnp.concatenate([b, b * b], axis=-1))
    mu_a, mean_aa, mean_ab = (stats_a[..., i * C : (i + 1) * C] for i in range(3))
    mu_b, mean_bb = stats_b[..., :C], stats_b[..., C:]
    var_a = mean_aa - mu_a * mu_a
    var_b = mean_bb - mu_b * mu_b
    cov_ab = mean_ab - mu_a * mu_b
    numerator = (2.0 * mu_a * mu_b + SSIM_C1) * (2.0 * cov_ab + SSIM_C2)
    denominator = (mu_a * mu_a + mu_b * mu_b + SSIM_C1) * (var_a + var_b + SSIM_C2)
    return numerator / denominator


def ssim_dissimilarity(a: ArrayLike, b: ArrayLike) -> jax.Array:
    """(..., H, W, C) x2 -> (..., H, W, C) ``(1 - SSIM) / 2`` clipped to [0, 1] (as Monodepth2)."""
    return jnp.clip(0.5 * (1.0 - ssim(a, b)), 0.0, 1.0)


def _photometric_error_xla(a: jax.Array, b: jax.Array, l1_weight: float) -> jax.Array:
    l1 = jnp.mean(jnp.abs(a - b), axis=-1)
    structure = jnp.mean(ssim_dissimilarity(a, b), axis=-1)
    return l1_weight * l1 + (1.0 - l1_weight) * structure


def _photometric_error_cpu(a, b, l1_weight):
    return kernels.ops.photometric_error(a, b, l1_weight)


def _photometric_error_grads_cpu(a, b, cotangent, l1_weight):
    return kernels.ops.photometric_error_grads(a, b, cotangent, l1_weight)


def _photometric_error_grads_xla(a, b, cotangent, l1_weight):
    return jax.vjp(lambda a, b: _photometric_error_xla(a, b, l1_weight), a, b)[1](cotangent)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _photometric_error_kernels(a: jax.Array, b: jax.Array, l1_weight: float) -> jax.Array:
    """The C++ kernels where this lowers for CPU, the pure-JAX error elsewhere."""
    return jax.lax.platform_dependent(
        a, b, cpu=functools.partial(_photometric_error_cpu, l1_weight=l1_weight),
        default=functools.partial(_photometric_error_xla, l1_weight=l1_weight))


def _photometric_error_kernels_fwd(a, b, l1_weight):
    return _photometric_error_kernels(a, b, l1_weight), (a, b)


def _photometric_error_kernels_bwd(l1_weight, residuals, cotangent):
    a, b = residuals
    return jax.lax.platform_dependent(
        a, b, cotangent, cpu=functools.partial(_photometric_error_grads_cpu, l1_weight=l1_weight),
        default=functools.partial(_photometric_error_grads_xla, l1_weight=l1_weight))


_photometric_error_kernels.defvjp(_photometric_error_kernels_fwd, _photometric_error_kernels_bwd)


def photometric_error(
    a: ArrayLike, b: ArrayLike, l1_weight: float = 0.15, *, implementation: str | None = None
) -> jax.Array:
    """sigma(a, b) of DESIGN 2.2: (..., H, W, C) x2 -> (..., H, W).

    ``l1_weight * mean_c |a - b| + (1 - l1_weight) * mean_c (1 - SSIM(a, b)) / 2``.
    ``implementation`` as for the warps (``hrjax.kernels``): on CPU the error and its gradients
    are C++ loops by default (XLA materialised the box statistics image-sized many times over);
    values and gradients agree to float rounding.
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b, a.dtype)
    if kernels.use_cpu_kernels(implementation, a.dtype) and min(a.shape[-3:-1]) >= 2:
        shape = jnp.broadcast_shapes(a.shape, b.shape)
        a, b = jnp.broadcast_to(a, shape), jnp.broadcast_to(b, shape)
        return _photometric_error_kernels(*jax_values(a, b), float(l1_weight))
    return _photometric_error_xla(a, b, l1_weight)


def depth_inconsistency(projected: ArrayLike, sampled: ArrayLike) -> jax.Array:
    """D^diff = |D^pro - D^warp| / (D^pro + D^warp), clipped to [0, 1]; any shape.

    Where the denominator is not positive (a point behind the camera, or sampled outside the
    reference image) the value is 1, with a finite zero gradient; such pixels are invalid anyway.
    """
    projected = jnp.asarray(projected)
    sampled = jnp.asarray(sampled, projected.dtype)
    total = projected + sampled
    positive = total > 0
    ratio = jnp.abs(projected - sampled) / jnp.where(positive, total, 1.0)
    return jnp.clip(jnp.where(positive, ratio, 1.0), 0.0, 1.0)


def smoothness_loss(depth: ArrayLike, image: ArrayLike, normalization: str = "max") -> jax.Array:
    """Edge-aware first-order smoothness of normalised depth: (..., H, W), (..., H, W, C) -> (...).

    ``mean |d_x (D / norm D)| exp(-mean_c |d_x X|) + mean |d_y (D / norm D)| exp(-mean_c |d_y X|)``
    with forward differences, ``norm D`` the per-image maximum (official code, "max") or
    minimum (the paper's text, "min"). The normalisation keeps its gradient.
    """
    depth = jnp.asarray(depth)
    image = jnp.asarray(image, depth.dtype)
    if normalization == "max":
        norm = jnp.max(depth, axis=(-2, -1), keepdims=True)
    elif normalization == "min":
        norm = jnp.min(depth, axis=(-2, -1), keepdims=True)
    else:
        raise HrjaxError(
            f"smoothness normalization {normalization!r} is not one of "
            f"{', '.join(SMOOTHNESS_NORMALIZATIONS)} (loss.smoothness_normalization)"
        )
    d = depth / norm
    grad_d_x = jnp.abs(d[..., :, 1:] - d[..., :, :-1])
    grad_d_y = jnp.abs(d[..., 1:, :] - d[..., :-1, :])
    grad_x_x = jnp.mean(jnp.abs(image[..., :, 1:, :] - image[..., :, :-1, :]), axis=-1)
    grad_x_y = jnp.mean(jnp.abs(image[..., 1:, :, :] - image[..., :-1, :, :]), axis=-1)
    return jnp.mean(grad_d_x * jnp.exp(-grad_x_x), axis=(-2, -1)) + jnp.mean(
        grad_d_y * jnp.exp(-grad_x_y), axis=(-2, -1)
    )


def masked_mean(values: ArrayLike, mask: ArrayLike) -> jax.Array:
    """sum(values * mask) / sum(mask) over the last two axes (H, W) -> (...); 0 for an empty mask."""
    values = jnp.asarray(values)
    mask = jnp.asarray(mask, values.dtype)
    count = jnp.sum(mask, axis=(-2, -1))
    return jnp.sum(values * mask, axis=(-2, -1)) / jnp.maximum(count, 1.0)


class PairLosses(NamedTuple):
    """Losses of one direction, level and scale for one example, and the maps they used."""

    photometric: jax.Array  # () L^R_(m,n)
    geometry: jax.Array  # () L^GC_(m,n)
    valid: jax.Array  # (H, W) 1 where the target point projects into the reference image
    auto_mask: jax.Array  # (H, W) M^auto, 0/1, no gradient
    weight_mask: jax.Array  # (H, W) M^weight = 1 - D^diff (ones when disabled)
    depth_inconsistency: jax.Array  # (H, W) D^diff
    error: jax.Array  # (H, W) sigma(X^w, target)
    warped: jax.Array  # (H, W, C) X^w, the target synthesised from the reference


def pair_losses(
    target: ArrayLike,
    reference: ArrayLike,
    tgt_depth: ArrayLike,
    ref_depth: ArrayLike,
    T_ref_from_tgt: ArrayLike,
    K: ArrayLike,
    *,
    l1_weight: float = 0.15,
    auto_mask: bool = True,
    weight_mask: bool = True,
    identity_error: ArrayLike | None = None,
) -> PairLosses:
    """L^R and L^GC (DESIGN 2.2) for one example, one direction, one level and one scale.

    Args:
      target, reference: (H, W, C) images.
      tgt_depth, ref_depth: (H, W) full-resolution depths of the two views.
      T_ref_from_tgt: (4, 4) pose; K: (3, 3) intrinsics.
      l1_weight: lambda of sigma (0.15).
      auto_mask: use M^auto = [sigma(X^w, target) < sigma(reference, target)]; else all ones.
      weight_mask: use M^weight = 1 - D^diff in L^R; else all ones.
      identity_error: optional precomputed (H, W) sigma(reference, target) for the auto-mask
        (it does not depend on level or scale).

    Both losses are means over the valid pixels (pixels whose point lands inside the reference
    image in front of the camera): ``sum(valid * M * x) / sum(valid)``, 0 if none is valid. The
    auto-mask is a 0/1 mask without gradient; the weight mask keeps its gradient.
    """
    target = jnp.asarray(target)
    warped, valid, projected, sampled = inverse_warp(
        reference, tgt_depth, T_ref_from_tgt, K, ref_depth
    )
    error = photometric_error(warped, target, l1_weight)
    diff = depth_inconsistency(projected, sampled)
    if auto_mask:
        if identity_error is None:
            identity_error = photometric_error(reference, target, l1_weight)
        mask_auto = jax.lax.stop_gradient((error < identity_error).astype(error.dtype))
    else:
        mask_auto = jnp.ones_like(error)
    mask_weight = 1.0 - diff if weight_mask else jnp.ones_like(error)
    photometric = masked_mean(mask_weight * mask_auto * error, valid)
    geometry = masked_mean(mask_auto * diff, valid)
    return PairLosses(photometric, geometry, valid, mask_auto, mask_weight, diff, error, warped)
