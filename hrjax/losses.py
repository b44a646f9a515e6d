"""Per-pixel and per-example losses of the method (design.md 2.2): photometric, geometry, smoothness.

Every function works on one example and broadcasts over leading batch dimensions where its
docstring says so; ``pair_losses`` is per example (vmap it over the batch).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax import kernels
from hrjax.choices import AUTO_MASK_ERRORS, MASKED_MEAN_OVER, SMOOTHNESS_NORMALIZATIONS
from hrjax.config import LossConfig
from hrjax.errors import HrjaxError
from hrjax.geometry import inverse_warp
from hrjax.jax_util import jax_values
from hrjax.kernels import dispatch

# SSIM stabilisers for images in [0, 1] (Wang et al. 2004 with L = 1; Monodepth2, SC-SfMLearner).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


# The official code's losses see its data transform's output (custom_transforms.Normalize with
# mean 0.45 and std 0.225 in every channel): loss.loss_images="normalized". The same constants
# as the networks' input normalisation (hrjax.models.resnet.IMAGE_MEAN, IMAGE_STD).
LOSS_IMAGE_MEAN = 0.45
LOSS_IMAGE_STD = 0.225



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


def _photometric_error_xla(
    a: jax.Array, b: jax.Array, l1_weight: float, clip_l1: bool = False
) -> jax.Array:
    difference = jnp.abs(a - b)
    if clip_l1:
        difference = jnp.clip(difference, 0.0, 1.0)
    l1 = jnp.mean(difference, axis=-1)
    structure = jnp.mean(ssim_dissimilarity(a, b), axis=-1)
    return l1_weight * l1 + (1.0 - l1_weight) * structure


@functools.cache
def _photometric_error_kernels(l1_weight: float):
    """``(a, b) -> sigma``: the C++ kernels where this lowers for CPU, the pure-JAX error elsewhere."""
    def backward_xla(a, b, cotangent):
        return jax.vjp(lambda a, b: _photometric_error_xla(a, b, l1_weight), a, b)[1](cotangent)

    return dispatch.custom_vjp_op(
        functools.partial(kernels.ops.photometric_error, l1_weight=l1_weight),
        functools.partial(_photometric_error_xla, l1_weight=l1_weight),
        functools.partial(kernels.ops.photometric_error_grads, l1_weight=l1_weight),
        backward_xla,
    )


def photometric_error(
    a: ArrayLike,
    b: ArrayLike,
    l1_weight: float = 0.15,
    *,
    implementation: str | None = None,
    clip_l1: bool = False,
) -> jax.Array:
    """sigma(a, b) of design.md 2.2: (..., H, W, C) x2 -> (..., H, W).

    ``l1_weight * mean_c |a - b| + (1 - l1_weight) * mean_c (1 - SSIM(a, b)) / 2``.
    ``implementation`` as for the warps (``hrjax.kernels``): on CPU the error and its gradients
    are C++ loops by default (XLA materialised the box statistics image-sized many times over);
    values and gradients agree to float rounding.

    ``clip_l1``: each channel's ``|a - b|`` clipped to [0, 1] before the channel mean, as the
    official code does (it matters only for images outside [0, 1], e.g. ``normalize_image``'s).
    The channel mean of the official per-channel map ``0.15 clip|a - b| + 0.85 (1 - SSIM) / 2``
    is exactly this error. With the CPU kernels it is their unclipped error less
    ``l1_weight * mean_c max(|a - b| - 1, 0)`` (pure JAX), equal to float rounding.
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b, a.dtype)
    if kernels.use_cpu_kernels(implementation, a.dtype) and min(a.shape[-3:-1]) >= 2:
        shape = jnp.broadcast_shapes(a.shape, b.shape)
        a, b = jnp.broadcast_to(a, shape), jnp.broadcast_to(b, shape)
        error = _photometric_error_kernels(float(l1_weight))(*jax_values(a, b))
        if clip_l1:
            excess = jnp.maximum(jnp.abs(a - b) - 1.0, 0.0)
            error = error - l1_weight * jnp.mean(excess, axis=-1)
        return error
    return _photometric_error_xla(a, b, l1_weight, clip_l1=clip_l1)


def l1_error(a: ArrayLike, b: ArrayLike, *, clip: bool = False) -> jax.Array:
    """(..., H, W, C) x2 -> (..., H, W) ``mean_c |a - b|``, each channel clipped to [0, 1] first
    if ``clip``: the official code's auto-mask compares these (loss.auto_mask_error="l1")."""
    a = jnp.asarray(a)
    difference = jnp.abs(a - jnp.asarray(b, a.dtype))
    if clip:
        difference = jnp.clip(difference, 0.0, 1.0)
    return jnp.mean(difference, axis=-1)


def normalize_image(image: ArrayLike) -> jax.Array:
    """``(x - 0.45) / 0.225``: the images the official code's losses see (loss.loss_images)."""
    return (jnp.asarray(image) - LOSS_IMAGE_MEAN) / LOSS_IMAGE_STD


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


def mean_of_sums(
    total: ArrayLike, count: ArrayLike, *, elements_per_pixel: int = 1, min_elements: int = 0
) -> jax.Array:
    """``total / count`` (any shape), 0 where ``count`` is 0 and, with ``min_elements`` > 0, where
    the mask keeps ``min_elements`` elements or fewer (``count * elements_per_pixel``).

    The official code's ``mean_on_mask``: its (B, 1, H, W) mask is expanded to the channels of the
    quantity (``elements_per_pixel``: 3 for the photometric map, 1 for D^diff) and a term whose
    mask keeps 10000 elements or fewer is a constant 0 (no gradient).
    """
    total = jnp.asarray(total)
    count = jnp.asarray(count, total.dtype)
    mean = total / jnp.maximum(count, 1.0)
    if min_elements > 0:
        mean = jnp.where(count * elements_per_pixel > min_elements, mean, jnp.zeros_like(mean))
    return mean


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
    # The sums and the count behind photometric and geometry (for reductions over a batch):
    photometric_sum: jax.Array  # () sum(valid M^auto M^weight sigma)
    geometry_sum: jax.Array  # () sum(valid M^auto D^diff)
    count: jax.Array  # () pixels divided by: sum(valid), or sum(valid M^auto) (mean_over)


@dataclasses.dataclass(frozen=True)
class PairLossOptions:
    """How L^R and L^GC of one pair are computed and reduced, checked once when built.

    l1_weight: lambda of sigma (0.15).
    auto_mask: use M^auto = [e(X^w, target) < e(reference, target)]; else all ones.
    weight_mask: use M^weight = 1 - D^diff in L^R; else all ones.
    auto_mask_error: e of the auto-mask: "photometric" (sigma) or "l1" (the official code:
      ``mean_c clip(|X^w - target|, 0, 1)`` against the unclipped ``mean_c |reference - target|``).
    mean_over: "valid" (``sum(valid)`` divides) or "valid_and_auto_mask" (the official code:
      ``sum(valid M^auto)``, the pixels the means are taken over).
    min_mask_elements: > 0: each loss is 0 unless its mask keeps more than this many elements,
      counted per channel of the quantity (C per pixel for L^R, 1 for L^GC), as the official
      ``mean_on_mask`` (10000; there it counts the whole batch: loss.batch_reduction).
    clip_l1: sigma's per-channel ``|X^w - target|`` clipped to [0, 1] (the official code; it
      matters for normalised images).
    """

    l1_weight: float = 0.15
    auto_mask: bool = True
    weight_mask: bool = True
    auto_mask_error: str = "photometric"
    mean_over: str = "valid"
    min_mask_elements: int = 0
    clip_l1: bool = False

    def __post_init__(self):
        if self.auto_mask_error not in AUTO_MASK_ERRORS:
            raise HrjaxError(
                f"auto-mask error {self.auto_mask_error!r} is not one of {', '.join(AUTO_MASK_ERRORS)} "
                "(loss.auto_mask_error)"
            )
        if self.mean_over not in MASKED_MEAN_OVER:
            raise HrjaxError(
                f"masked mean over {self.mean_over!r} is not one of {', '.join(MASKED_MEAN_OVER)} "
                "(loss.masked_mean_over)"
            )

    @classmethod
    def from_config(cls, loss_config: LossConfig) -> "PairLossOptions":
        """The options ``loss_config`` selects for each pair. With ``batch_reduction="pooled"``
        the threshold is 0 here: it applies to the batch's count, after the per-pair losses."""
        pooled = loss_config.batch_reduction == "pooled"
        return cls(
            l1_weight=loss_config.l1_weight,
            auto_mask=loss_config.auto_mask,
            weight_mask=loss_config.weight_mask,
            auto_mask_error=loss_config.auto_mask_error,
            mean_over=loss_config.masked_mean_over,
            min_mask_elements=0 if pooled else loss_config.min_mask_elements,
            clip_l1=loss_config.loss_images == "normalized",
        )


def _options(options: PairLossOptions | None, overrides: dict) -> PairLossOptions:
    """``options`` (default ``PairLossOptions()``) with keyword ``overrides`` of its fields."""
    options = PairLossOptions() if options is None else options
    return dataclasses.replace(options, **overrides) if overrides else options


def pair_losses(
    target: ArrayLike,
    reference: ArrayLike,
    tgt_depth: ArrayLike,
    ref_depth: ArrayLike,
    T_ref_from_tgt: ArrayLike,
    K: ArrayLike,
    options: PairLossOptions | None = None,
    *,
    identity_error: ArrayLike | None = None,
    **overrides,
) -> PairLosses:
    """L^R and L^GC (design.md 2.2) for one example, one direction, one level and one scale.

    Args:
      target, reference: (H, W, C) images.
      tgt_depth, ref_depth: (H, W) full-resolution depths of the two views.
      T_ref_from_tgt: (4, 4) pose; K: (3, 3) intrinsics.
      options, identity_error, overrides: as ``losses_from_warp``.

    ``inverse_warp`` of the reference with the target's depth, then ``losses_from_warp``.
    """
    warped, valid, projected, sampled = inverse_warp(
        reference, tgt_depth, T_ref_from_tgt, K, ref_depth
    )
    return losses_from_warp(target, reference, warped, valid, projected, sampled,
                            _options(options, overrides), identity_error=identity_error)


def losses_from_warp(
    target: ArrayLike,
    reference: ArrayLike | None,
    warped: ArrayLike,
    valid: ArrayLike,
    projected: ArrayLike,
    sampled: ArrayLike,
    options: PairLossOptions | None = None,
    *,
    identity_error: ArrayLike | None = None,
    **overrides,
) -> PairLosses:
    """L^R and L^GC of one example from the outputs of ``inverse_warp``.

    Args:
      target: (H, W, C) image; reference: (H, W, C) image, for the auto-mask's comparison (may be
        None when ``identity_error`` is given or ``options.auto_mask`` is off).
      warped, valid, projected, sampled: (H, W, C), (H, W) x3: X^w, the valid mask, D^pro, D^warp.
      options: ``PairLossOptions`` (default: design.md 2.2); ``overrides``: some of its fields as
        keywords (``auto_mask=False``), checked as the options are.
      identity_error: optional precomputed (H, W) e(reference, target) for the auto-mask
        (it does not depend on level or scale); it must be the error ``auto_mask_error`` names.

    With the defaults, both losses are means over the valid pixels (pixels whose point lands
    inside the reference image in front of the camera): ``sum(valid * M * x) / sum(valid)``, 0 if
    none is valid. The auto-mask is a 0/1 mask without gradient; the weight mask keeps its
    gradient.
    """
    o = _options(options, overrides)
    target = jnp.asarray(target)
    warped = jnp.asarray(warped, target.dtype)
    valid = jnp.asarray(valid, target.dtype)
    error = photometric_error(warped, target, o.l1_weight, clip_l1=o.clip_l1)
    diff = depth_inconsistency(projected, sampled)
    if o.auto_mask:
        if identity_error is None:
            if o.auto_mask_error == "l1":  # unclipped, as the official code
                identity_error = l1_error(reference, target)
            else:
                identity_error = photometric_error(reference, target, o.l1_weight, clip_l1=o.clip_l1)
        compared = l1_error(warped, target, clip=True) if o.auto_mask_error == "l1" else error
        mask_auto = jax.lax.stop_gradient((compared < identity_error).astype(error.dtype))
    else:
        mask_auto = jnp.ones_like(error)
    mask_weight = 1.0 - diff if o.weight_mask else jnp.ones_like(error)
    photometric_map = mask_weight * mask_auto * error
    geometry_map = mask_auto * diff
    photometric_sum = jnp.sum(photometric_map * valid, axis=(-2, -1))
    geometry_sum = jnp.sum(geometry_map * valid, axis=(-2, -1))
    mask = valid if o.mean_over == "valid" else valid * mask_auto
    count = jnp.sum(mask, axis=(-2, -1))
    if o.mean_over == "valid" and o.min_mask_elements <= 0:
        photometric = masked_mean(photometric_map, valid)
        geometry = masked_mean(geometry_map, valid)
    else:
        channels = target.shape[-1]
        photometric = mean_of_sums(
            photometric_sum, count, elements_per_pixel=channels, min_elements=o.min_mask_elements
        )
        geometry = mean_of_sums(geometry_sum, count, min_elements=o.min_mask_elements)
    return PairLosses(
        photometric,
        geometry,
        valid,
        mask_auto,
        mask_weight,
        diff,
        error,
        warped,
        photometric_sum,
        geometry_sum,
        count,
    )
