"""The augmented view X^t_aug: forward warp through T_aug, then the hole filling (design.md 2.3)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.augment.holes import collision_free_hits, diffuse_fill, gauss_padding, hole_masks, telea_fill
from hrjax.augment.sharpen import sharpen_depth
from hrjax.choices import FILLERS, PADDINGS
from hrjax.config import AugmentConfig
from hrjax.geometry import forward_warp, landing_counts


@dataclasses.dataclass(frozen=True)
class ViewOptions:
    """How an augmented view is rendered, checked once when built.

    dilation: side of the square kernel of dilate(H') (``holes.dilate``: an even size has
      cv2's anchor, the official 4 reaches two pixels up/left and one down/right).
    radius: Telea's inpainting radius.
    filler: "telea" (OpenCV on the host, via a host callback) or "diffuse" (pure JAX).
    diffuse_iterations: passes of the diffuse filler; None: dilation // 2, the fewest that
      reach every H3 pixel.
    sharpen: splat ``sharpen.sharpen_depth(depth, sharpen_radius)`` (the official ``sharp``).
    collision_mask: H' drops the hit pixels next to a collision (``holes.collision_free_hits``).
    padding: what the pixels outside H2 get: "zero" or "gauss" (``holes.gauss_padding`` of
      standard normal noise, the official ``--aug-padding gauss``).
    """

    dilation: int = 3
    radius: int = 3
    filler: str = "telea"
    diffuse_iterations: int | None = None
    sharpen: bool = False
    sharpen_radius: int = 16
    collision_mask: bool = False
    padding: str = "zero"

    def __post_init__(self):
        if self.filler not in FILLERS:
            raise ValueError(f"filler {self.filler!r} is not one of {FILLERS}")
        if self.padding not in PADDINGS:
            raise ValueError(f"padding {self.padding!r} is not one of {PADDINGS}")

    @classmethod
    def from_config(cls, config: AugmentConfig) -> "ViewOptions":
        """The options ``config`` selects."""
        return cls(
            dilation=4 if config.dilation_4x4 else config.dilation,
            radius=config.inpaint_radius,
            filler=config.filler,
            sharpen=config.sharpen_depth,
            sharpen_radius=config.sharpen_radius,
            collision_mask=config.collision_mask,
            padding=config.padding,
        )


class AugmentedView(NamedTuple):
    """One augmented view (a leading batch axis on every field when vmapped)."""

    image: jax.Array  # (H, W, C) X^t_aug: splatted colours on hits, filled H3 pixels, 0 elsewhere
    depth: jax.Array  # (H, W) z of the splatted points in the new camera, 0 where nothing landed
    hit: jax.Array  # (H, W) 0/1 H' (with collision_mask the depth is 0 outside it as well)
    dilated: jax.Array  # (H, W) 0/1 H2 = dilate(H')
    fill: jax.Array  # (H, W) 0/1 H3 = H2 - H'
    telea_ms: jax.Array  # () float32 host milliseconds of Telea (0 for the diffuse filler)


def augment_view(
    image: ArrayLike,
    depth: ArrayLike,
    T_aug: ArrayLike,
    K: ArrayLike,
    options: ViewOptions | None = None,
    *,
    noise_key: jax.Array | None = None,
    **overrides,
) -> AugmentedView:
    """The view of one example from the camera moved by ``T_aug`` (T_new_from_old).

    Args:
      image: (H, W, C) frame X^t, floats in [0, 1].
      depth: (H, W) its (predicted) depth; stop_gradient'ed here.
      T_aug: (4, 4) maps X^t's camera points to the new camera's.
      K: (3, 3) intrinsics of both views.
      options: ``ViewOptions`` (default ``ViewOptions()``); ``overrides``: some of its fields as
        keywords (``filler="diffuse"``), checked as the options are.
      noise_key: the key of the padding noise, needed with ``padding="gauss"``.
    """
    o = ViewOptions() if options is None else options
    o = dataclasses.replace(o, **overrides) if overrides else o
    if o.padding == "gauss" and noise_key is None:
        raise ValueError("padding='gauss' needs a noise_key")
    image = jnp.asarray(image)
    depth = jax.lax.stop_gradient(jnp.asarray(depth, image.dtype))
    if o.sharpen:
        depth = sharpen_depth(depth, o.sharpen_radius)
    splat, splat_depth, hit = forward_warp(image, depth, T_aug, K)
    if o.collision_mask:
        hit = collision_free_hits(hit, landing_counts(depth, T_aug, K))
        splat = splat * hit[..., None]
        splat_depth = splat_depth * hit
    hit, dilated, fill = hole_masks(hit, o.dilation)
    if o.filler == "telea":
        augmented, elapsed_ms = telea_fill(splat, hit, fill, o.radius)
    else:
        iterations = max(1, o.dilation // 2) if o.diffuse_iterations is None else o.diffuse_iterations
        augmented = diffuse_fill(splat, hit, fill, iterations)
        elapsed_ms = jnp.zeros((), jnp.float32)
    if o.padding == "gauss":
        noise = jax.random.normal(noise_key, augmented.shape, augmented.dtype)
        augmented = jnp.where(dilated[..., None] > 0, augmented, gauss_padding(noise))
    return AugmentedView(augmented, splat_depth, hit, dilated, fill, elapsed_ms)


def augment_view_timed(image, depth, T_aug, K, **options) -> tuple[tuple[jax.Array, ...], jax.Array]:
    """The old form of ``augment_view``: ((image, depth, hit, dilated, fill), telea_ms)."""
    view = augment_view(image, depth, T_aug, K, **options)
    return tuple(view[:5]), view.telea_ms
