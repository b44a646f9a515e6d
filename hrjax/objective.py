"""The loss of one batch: both directions, all levels and scales, stop_D (design.md 2.2), L_aug (2.3).

Term names (flat, for metrics.jsonl): ``photo/{fwd,bwd}/m{m}/s{n}`` and ``gc/{fwd,bwd}/m{m}/s{n}``
are L^R_(m,n) and L^GC_(m,n) (batch means; m = 1..M is the PoseNet level, n = 0..3 the depth
scale, 0 the finest; ``fwd`` has target X^{t+1}, ``bwd`` the swapped pair), ``smooth/tgt``,
``smooth/ref``, and the sums ``photometric`` (L^R), ``geometry`` (L^GC), ``smooth``
(L^smooth), ``total``, ``mask/auto_kept`` (the auto-mask's share of the valid pixels) and the
diagnostics ``depth/spread`` and ``pose/translation`` (``diagnostics``); ``total_loss`` adds ``unsupervised``, ``augment``, ``augment/active`` and
``aug/...``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.augment.term import augment_start_step, augmentation_term, example_keys  # noqa: F401 -- old paths
from hrjax.config import Config, LossConfig
from hrjax.errors import HrjaxError
from hrjax.losses import (
    PairLossOptions,
    l1_error,
    mean_of_sums,
    normalize_image,
    pair_losses,
    photometric_error,
    smoothness_loss,
)
from hrjax.median import median
from hrjax.refinement import refine_poses

DIRECTIONS = ("fwd", "bwd")


def upsample(maps: ArrayLike, height: int, width: int) -> jax.Array:
    """(B, h, w) -> (B, height, width), bilinear, half-pixel centres (torch align_corners=False)."""
    maps = jnp.asarray(maps)
    if maps.shape[-2:] == (height, width):
        return maps
    return jax.image.resize(maps, maps.shape[:-2] + (height, width), method="linear")


def upsample_nearest(maps: ArrayLike, height: int, width: int) -> jax.Array:
    """(B, h, w) -> (B, height, width) by nearest neighbour (torch's ``mode="nearest"``: source
    pixel floor(i * h / height)); an integer factor repeats each pixel."""
    maps = jnp.asarray(maps)
    h, w = maps.shape[-2:]
    if (h, w) == (height, width):
        return maps
    rows = (jnp.arange(height) * h) // height
    cols = (jnp.arange(width) * w) // width
    return maps[..., rows[:, None], cols[None, :]]


def predict_depths(
    depth_net, target: ArrayLike, reference: ArrayLike, num_scales: int = 4,
    upsampling: str = "bilinear_disparity",
) -> tuple[list[jax.Array], list[jax.Array]]:
    """Full-resolution depths of both frames at the ``num_scales`` finest scales.

    The DepthNet runs once on the (2B, H, W, 3) concatenation [target; reference], so in training
    mode its BatchNorm statistics are those of both frames together (one running-statistics
    update per step). ``upsampling`` (``loss.depth_upsampling``): "bilinear_disparity" upsamples
    every disparity to (H, W) before depth = 1 / disparity; "nearest_depth" inverts at the
    coarse scale and repeats pixels, as the official code does.

    Returns:
      (tgt_depths, ref_depths): two lists of ``num_scales`` (B, H, W) depths, finest first.
    """
    target = jnp.asarray(target)
    reference = jnp.asarray(reference)
    B, H, W = target.shape[:3]
    disparities = depth_net(jnp.concatenate([target, reference], axis=0))
    if len(disparities) < num_scales:
        raise HrjaxError(
            f"loss.num_scales is {num_scales} but the DepthNet returns {len(disparities)} scales"
        )
    if upsampling == "nearest_depth":
        depths = [upsample_nearest(1.0 / disp, H, W) for disp in disparities[:num_scales]]
    else:
        depths = [1.0 / upsample(disp, H, W) for disp in disparities[:num_scales]]
    return [d[:B] for d in depths], [d[B:] for d in depths]


def predict_poses(
    pose_nets,
    target: ArrayLike,
    reference: ArrayLike,
    tgt_depth: ArrayLike,
    ref_depth: ArrayLike,
    K: ArrayLike,
    *,
    order: str = "consistent",
) -> tuple[list[jax.Array], list[jax.Array]]:
    """The refined pose chains of both directions.

    One ``refine_poses`` call on the 2B pairs [(target, reference); (reference, target)] (the
    backward direction is the swapped pair with the reference's depth for its virtual views), so
    each PoseNet's BatchNorm statistics cover both directions.

    Returns:
      (poses_fwd, poses_bwd): M (B, 4, 4) poses each; forward ones are T_ref_from_tgt,
      backward ones T_tgt_from_ref.
    """
    target = jnp.asarray(target)
    reference = jnp.asarray(reference)
    B = target.shape[0]
    poses = refine_poses(
        pose_nets,
        jnp.concatenate([target, reference], axis=0),
        jnp.concatenate([reference, target], axis=0),
        jnp.concatenate([jnp.asarray(tgt_depth), jnp.asarray(ref_depth)], axis=0),
        jnp.concatenate([jnp.asarray(K), jnp.asarray(K)], axis=0),
        order=order,
    )
    return [T[:B] for T in poses], [T[B:] for T in poses]


def losses_from_predictions(
    tgt_depths: Sequence[ArrayLike],
    ref_depths: Sequence[ArrayLike],
    poses_fwd: Sequence[ArrayLike],
    poses_bwd: Sequence[ArrayLike],
    batch: Mapping[str, ArrayLike],
    loss_config: LossConfig,
    *,
    axis_name: str | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """alpha_1 L^R + alpha_2 L^GC + alpha_3 L^smooth from given depths and poses.

    Args:
      tgt_depths, ref_depths: N (B, H, W) full-resolution depths of target and reference, one per
        scale, finest first (all N are used; ``predict_depths`` takes ``loss_config.num_scales``).
      poses_fwd: M (B, 4, 4) T_ref_from_tgt, T_1 (coarsest) .. T_M.
      poses_bwd: M (B, 4, 4) T_tgt_from_ref of the swapped pair.
      batch: ``target`` (B, H, W, 3) = X^{t+1}, ``reference`` (B, H, W, 3) = X^t, ``K`` (B, 3, 3).
      loss_config: weights, masks, stop_D, the smoothness normalisation and the reductions.
      axis_name: only with ``loss_config.batch_reduction="pooled"`` under ``shard_map``/``pmap``
        (or a named ``vmap``) over shards of one batch: the counts are summed over the axis, so
        that the mean over the axis of each shard's terms (the train step's ``pmean``) is the
        pooled reduction of the global batch. Without it each shard pools its own examples, and
        the mean over shards equals the global pooling only where every shard's count is equal.

    L^R and L^GC are sums over both directions, levels m and scales n of batch reductions of
    the per-example losses (``pair_losses``): with ``batch_reduction="per_example"`` (default)
    the mean of the per-example means; with "pooled" (the official code) one sum of the
    numerators over the batch divided by one sum of the counts, and ``min_mask_elements``
    compared with the batch's count. With ``stop_depth_coarse`` every depth entering a level
    m < M is ``stop_gradient``ed. L^smooth is the sum over both frames of the batch mean of
    ``smoothness_loss`` on the finest depth (the same under both reductions: equal-sized
    images). ``loss_images="normalized"`` gives all three the official code's normalised images
    (``losses.normalize_image``; the networks see the [0, 1] images either way).

    Returns:
      (scalar loss, terms) with the term names of this module's docstring.
    """
    target = jnp.asarray(batch["target"])
    reference = jnp.asarray(batch["reference"])
    K = jnp.asarray(batch["K"], target.dtype)
    B = target.shape[0]
    if len(tgt_depths) != len(ref_depths) or not tgt_depths:
        raise HrjaxError(
            f"losses: {len(tgt_depths)} target and {len(ref_depths)} reference depth scales given"
        )
    if len(poses_fwd) != len(poses_bwd) or not poses_fwd:
        raise HrjaxError(
            f"losses: {len(poses_fwd)} forward and {len(poses_bwd)} backward poses given"
        )
    num_levels = len(poses_fwd)

    # Both directions at once: rows [:B] are forward (target X^{t+1}), rows [B:] backward.
    images_tgt = jnp.concatenate([target, reference], axis=0)
    images_ref = jnp.concatenate([reference, target], axis=0)
    K2 = jnp.concatenate([K, K], axis=0)
    options = PairLossOptions.from_config(loss_config)
    # The official code's losses see normalised images, each channel's |difference| clipped to
    # [0, 1] (in [0, 1] images the clip changes nothing, so the default keeps the kernels).
    if options.clip_l1:
        images_tgt, images_ref = normalize_image(images_tgt), normalize_image(images_ref)
    if options.auto_mask_error == "l1":
        identity_error = l1_error(images_ref, images_tgt)  # unclipped, as the official code
    else:
        identity_error = photometric_error(
            images_ref, images_tgt, options.l1_weight, clip_l1=options.clip_l1
        )
    pooled = loss_config.batch_reduction == "pooled"
    depths_tgt = [jnp.concatenate([t, r], axis=0) for t, r in zip(tgt_depths, ref_depths)]
    depths_ref = [jnp.concatenate([r, t], axis=0) for t, r in zip(tgt_depths, ref_depths)]

    # Every (level, scale) pair in one vmapped call (a much smaller graph than a Python loop,
    # and the graph's size dominates compile time); stop_D is applied per level before stacking.
    combos = [(m, n) for m in range(num_levels) for n in range(len(tgt_depths))]
    stacked_tgt, stacked_ref, stacked_poses = [], [], []
    for m, n in combos:
        d_tgt, d_ref = depths_tgt[n], depths_ref[n]
        if m < num_levels - 1 and loss_config.stop_depth_coarse:
            d_tgt = jax.lax.stop_gradient(d_tgt)
            d_ref = jax.lax.stop_gradient(d_ref)
        stacked_tgt.append(d_tgt)
        stacked_ref.append(d_ref)
        stacked_poses.append(
            jnp.concatenate([jnp.asarray(poses_fwd[m]), jnp.asarray(poses_bwd[m])], 0)
        )

    def one(tgt, ref, tgt_depth, ref_depth, T, K, identity):
        out = pair_losses(tgt, ref, tgt_depth, ref_depth, T, K, options, identity_error=identity)
        kept = jnp.sum(out.valid * out.auto_mask) / jnp.maximum(jnp.sum(out.valid), 1.0)
        if pooled:  # the numerators and the count, reduced over the batch below
            return (
                (out.photometric_sum, out.geometry_sum, out.count),
                jax.lax.stop_gradient(kept),
            )
        return (out.photometric, out.geometry), jax.lax.stop_gradient(kept)

    per_example = jax.vmap(one)  # over the 2B examples
    per_combo = jax.vmap(per_example, in_axes=(None, None, 0, 0, 0, None, None))
    reduced, kept = per_combo(
        images_tgt,
        images_ref,
        jnp.stack(stacked_tgt),
        jnp.stack(stacked_ref),
        jnp.stack(stacked_poses),
        K2,
        identity_error,
    )  # each (len(combos), 2B)
    if pooled:
        photo_sum, gc_sum, count = (
            jnp.sum(x.reshape(len(combos), 2, B), axis=-1) for x in reduced
        )
        count = jax.lax.stop_gradient(count)  # 0/1 masks: no gradient
        if axis_name is not None:
            # Each shard scaled by (shards / global count): the mean over shards is the pooled
            # mean of the global batch, value and gradient (the counts carry no gradient).
            shards = jax.lax.psum(1, axis_name)
            count = jax.lax.psum(count, axis_name)
            photo_sum, gc_sum = photo_sum * shards, gc_sum * shards
        min_elements = loss_config.min_mask_elements
        photo = mean_of_sums(
            photo_sum, count, elements_per_pixel=target.shape[-1], min_elements=min_elements
        )
        gc = mean_of_sums(gc_sum, count, min_elements=min_elements)
    else:
        photo, gc = (jnp.mean(x.reshape(len(combos), 2, B), axis=-1) for x in reduced)

    terms: dict[str, jax.Array] = {}
    for i, (m, n) in enumerate(combos):
        for d, direction in enumerate(DIRECTIONS):
            terms[f"photo/{direction}/m{m + 1}/s{n}"] = photo[i, d]
            terms[f"gc/{direction}/m{m + 1}/s{n}"] = gc[i, d]
    photometric = jnp.sum(photo)
    geometry = jnp.sum(gc)
    # Of the valid pixels, the fraction the auto-mask keeps (last level, finest scale, both
    # directions): near 0, the warps are no better than the unwarped reference anywhere.
    terms["mask/auto_kept"] = jnp.mean(kept[(num_levels - 1) * len(tgt_depths)])

    smooth_maps = smoothness_loss(depths_tgt[0], images_tgt, loss_config.smoothness_normalization)
    terms["smooth/tgt"] = jnp.mean(smooth_maps[:B])
    terms["smooth/ref"] = jnp.mean(smooth_maps[B:])
    smooth = terms["smooth/tgt"] + terms["smooth/ref"]

    total = (
        loss_config.photometric_weight * photometric
        + loss_config.geometry_weight * geometry
        + loss_config.smoothness_weight * smooth
    )
    terms.update(photometric=photometric, geometry=geometry, smooth=smooth, total=total)
    return total, terms


def _predict_and_score(
    model, batch: Mapping[str, ArrayLike], loss_config: LossConfig, axis_name: str | None = None
):
    target = jnp.asarray(batch["target"])
    reference = jnp.asarray(batch["reference"])
    K = jnp.asarray(batch["K"], target.dtype)
    tgt_depths, ref_depths = predict_depths(
        model.depth_net, target, reference, loss_config.num_scales, loss_config.depth_upsampling
    )
    poses_fwd, poses_bwd = predict_poses(
        model.pose_nets,
        target,
        reference,
        tgt_depths[0],
        ref_depths[0],
        K,
        order=loss_config.compose_order,
    )
    loss, terms = losses_from_predictions(
        tgt_depths,
        ref_depths,
        poses_fwd,
        poses_bwd,
        {"target": target, "reference": reference, "K": K},
        loss_config,
        axis_name=axis_name,
    )
    terms.update(diagnostics(tgt_depths[0], poses_fwd[-1]))
    return loss, terms, ref_depths[0]


def diagnostics(depth: ArrayLike, T_ref_from_tgt: ArrayLike) -> dict[str, jax.Array]:
    """Two numbers that show a degenerate solution early (no gradient flows through them):

    ``depth/spread``: batch mean of std(D) / mean(D) of the finest target depth; a DepthNet that
    has collapsed to a constant map gives 0. ``pose/translation``: batch mean of |t_M| / median(D),
    the motion relative to the scene; 0 means the warps no longer depend on the depth.
    """
    depth = jax.lax.stop_gradient(jnp.asarray(depth))
    flat = depth.reshape(depth.shape[0], -1)
    spread = jnp.std(flat, axis=-1) / jnp.mean(flat, axis=-1)
    t = jax.lax.stop_gradient(jnp.asarray(T_ref_from_tgt))[:, :3, 3]
    relative = jnp.linalg.norm(t, axis=-1) / median(flat)
    return {"depth/spread": jnp.mean(spread), "pose/translation": jnp.mean(relative)}


def unsupervised_loss(
    model, batch: Mapping[str, ArrayLike], loss_config: LossConfig, *, axis_name: str | None = None
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """alpha_1 L^R + alpha_2 L^GC + alpha_3 L^smooth of one batch with an ``HRModel``.

    Args:
      model: an ``HRModel`` (``depth_net``, ``pose_nets``); in training mode its BatchNorm
        statistics are updated (merge it with ``copy=True`` inside ``jax.grad``).
      batch: ``target`` (B, H, W, 3) = frame t+1, ``reference`` (B, H, W, 3) = frame t,
        ``K`` (B, 3, 3).
      loss_config: ``LossConfig``.
      axis_name: see ``losses_from_predictions`` (batch_reduction="pooled" over shards).

    Returns:
      (scalar loss, dict of named scalar terms; see the module docstring).
    """
    loss, terms, _ = _predict_and_score(model, batch, loss_config, axis_name)
    return loss, terms


def total_loss(
    model,
    batch: Mapping[str, ArrayLike],
    config: Config,
    key: jax.Array,
    step,
    *,
    axis_name: str | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L = alpha_1 L^R + alpha_2 L^GC + alpha_3 L^smooth + alpha_4 L_aug (design.md 2.2).

    L_aug (``hrjax.augment.augmentation_loss`` on the reference frame X^t with its finest
    predicted depth, stop_gradient'ed) is added when ``config.augment.enabled``, ``step >=
    augment_start_step(config)`` and a Bernoulli(``config.augment.probability``) draw from ``key``
    says so; ``jax.lax.cond`` skips its cost otherwise. ``step`` may be a traced integer.
    ``axis_name``: see ``losses_from_predictions`` (batch_reduction="pooled" over shards).

    Returns:
      (scalar loss, terms): the terms of ``unsupervised_loss``, plus ``augment`` (L_aug, 0 when
      skipped), ``augment/active`` (1.0 or 0.0) and ``aug/...`` when augmentation is enabled;
      ``total`` is the full loss.
    """
    loss, terms, ref_depth = _predict_and_score(model, batch, config.loss, axis_name)
    terms["unsupervised"] = loss
    if config.augment.enabled and config.loss.augment_weight != 0.0:
        aug_loss, active, aug_terms = augmentation_term(model, batch, ref_depth, config, key, step)
        loss = loss + config.loss.augment_weight * aug_loss
        terms.update(aug_terms)
        terms["augment"] = aug_loss
        terms["augment/active"] = active
    terms["total"] = loss
    return loss, terms
