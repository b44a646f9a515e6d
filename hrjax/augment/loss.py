"""The supervised pose loss on augmented views (docs/design.md, section 2.3, step 4)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.augment.sampling import matrix_to_euler, negated_pose, sample_pose
from hrjax.augment.view import AugmentedView, ViewOptions, augment_view
from hrjax.choices import ROTATION_DISTANCES, TRANSLATION_DISTANCES
from hrjax.config import AugmentConfig
from hrjax.geometry import invert, matrix_to_quaternion
from hrjax.median import median
from hrjax.refinement import PoseNetFn, refine_poses


def safe_norm(x: ArrayLike) -> jax.Array:
    """Euclidean norm over the last axis; 0 with gradient 0 at x = 0 (no NaN for a perfect pose)."""
    x = jnp.asarray(x)
    squared = jnp.sum(x * x, axis=-1)
    positive = squared > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


# The official augmentation_loss adds 1e-10 under each square root.
OFFICIAL_EPSILON = 1e-10


def official_euler_to_quaternion(angles: ArrayLike) -> jax.Array:
    """(..., 3) Euler angles -> (..., 4) (w, x, y, z) as the official ``euler2quat``
    (loss_functions.py), which reads the angles as (yaw, pitch, roll): the quaternion of
    R_z(a_0) R_y(a_1) R_x(a_2), not of the R_x R_y R_z its poses use."""
    angles = jnp.asarray(angles)
    cy, sy = jnp.cos(angles[..., 0] * 0.5), jnp.sin(angles[..., 0] * 0.5)
    cp, sp = jnp.cos(angles[..., 1] * 0.5), jnp.sin(angles[..., 1] * 0.5)
    cr, sr = jnp.cos(angles[..., 2] * 0.5), jnp.sin(angles[..., 2] * 0.5)
    w = cy * cp * cr + sy * sp * sr
    x = cy * cp * sr - sy * sp * cr
    y = sy * cp * sr + cy * sp * cr
    z = sy * cp * cr - cy * sp * sr
    return jnp.stack([w, x, y, z], axis=-1)


def _official_norm(x: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.sum(x * x, axis=-1) + OFFICIAL_EPSILON)


def pose_distances(
    T: ArrayLike, T_true: ArrayLike, translation: str = "norm", rotation: str = "quaternion"
) -> tuple[jax.Array, jax.Array]:
    """(..., 4, 4) poses -> (translation distance, rotation distance), each (...,).

    ``translation`` (``loss.augment_translation_distance``): "norm" ||t - t_true||, or
    "component_mean" mean_i sqrt((t_i - t_true_i)^2 + 1e-10) (official). ``rotation``
    (``loss.augment_rotation_distance``): "quaternion" ||q - q_true|| with w >= 0; "euler"
    sqrt(||e - e_true||^2 + 1e-10) of ``matrix_to_euler`` (official default); "quat" the same
    of ``official_euler_to_quaternion`` of those angles (official ``--augloss-mode quat``).
    """
    if translation not in TRANSLATION_DISTANCES:
        raise ValueError(f"translation distance {translation!r} is not one of {TRANSLATION_DISTANCES}")
    if rotation not in ROTATION_DISTANCES:
        raise ValueError(f"rotation distance {rotation!r} is not one of {ROTATION_DISTANCES}")
    T = jnp.asarray(T)
    T_true = jnp.asarray(T_true, T.dtype)
    dt = T[..., :3, 3] - T_true[..., :3, 3]
    if translation == "norm":
        translation_distance = safe_norm(dt)
    else:
        translation_distance = jnp.mean(jnp.sqrt(dt * dt + OFFICIAL_EPSILON), axis=-1)
    if rotation == "quaternion":
        rotation_distance = safe_norm(matrix_to_quaternion(T) - matrix_to_quaternion(T_true))
    else:
        angles, true_angles = matrix_to_euler(T), matrix_to_euler(T_true)
        if rotation == "quat":
            angles = official_euler_to_quaternion(angles)
            true_angles = official_euler_to_quaternion(true_angles)
        rotation_distance = _official_norm(angles - true_angles)
    return translation_distance, rotation_distance


def supervised_pose_loss(
    poses: Sequence[ArrayLike],
    T_aug: ArrayLike,
    w_t: ArrayLike,
    w_q: ArrayLike,
    *,
    translation_distance: str = "norm",
    rotation_distance: str = "quaternion",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """``sum_m mean_b ||t_m - t_aug|| e^-w_t + w_t + mean_b ||q_m - q_aug|| e^-w_q + w_q``.

    Args:
      poses: M (B, 4, 4) outputs T_1..T_M of the chain, in its T_ref_from_tgt convention.
      T_aug: (B, 4, 4) the known poses, in the same convention.
      w_t, w_q: learnable scalars (homoscedastic weights).
      translation_distance, rotation_distance: see ``pose_distances``.

    Returns the loss and its terms: "aug/m{m}/trans", "aug/m{m}/rot" (batch means of the
    distances, m from 1), "aug/total" (the loss), "aug/w_t", "aug/w_q".
    """
    T_aug = jax.lax.stop_gradient(jnp.asarray(T_aug))
    w_t = jnp.asarray(w_t)
    w_q = jnp.asarray(w_q)
    total = jnp.zeros((), jnp.result_type(T_aug.dtype, w_t.dtype))
    terms = {}
    for level, T_m in enumerate(poses, start=1):
        translation, rotation = pose_distances(T_m, T_aug, translation_distance, rotation_distance)
        translation, rotation = jnp.mean(translation), jnp.mean(rotation)
        total = total + translation * jnp.exp(-w_t) + w_t + rotation * jnp.exp(-w_q) + w_q
        terms[f"aug/m{level}/trans"] = translation
        terms[f"aug/m{level}/rot"] = rotation
    terms["aug/total"] = total
    terms["aug/w_t"] = w_t
    terms["aug/w_q"] = w_q
    return total, terms


def sample_poses(
    key: jax.Array,
    batch_size: int,
    config: AugmentConfig,
    dtype=jnp.float32,
    translation_scale: ArrayLike | None = None,
) -> jax.Array:
    """(B, 4, 4) T_aug, one per example: from ``jax.random.split(key, batch_size)``, or from
    ``key`` itself when it is a (B,) array of typed per-example keys. ``translation_scale`` (B,)
    multiplies each sampled translation (the scene scale of relative units)."""
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    per_example = jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.ndim == 1
    if per_example and key.shape[0] != batch_size:
        raise ValueError(f"{key.shape[0]} per-example keys for a batch of {batch_size}")
    keys = key if per_example else jax.random.split(key, batch_size)
    T_aug = jax.vmap(sample_pose, in_axes=(0, None, None))(keys, config, dtype)
    if translation_scale is not None:
        scale = jnp.asarray(translation_scale, dtype).reshape(batch_size, 1)
        T_aug = T_aug.at[:, :3, 3].multiply(scale)
    return T_aug


def scene_scale(depth: ArrayLike) -> jax.Array:
    """(B, H, W) depth -> (B,) its per-example median, the unit of relative translations."""
    depth = jax.lax.stop_gradient(jnp.asarray(depth))
    return median(depth.reshape(depth.shape[0], -1))


def augmentation_poses(key: jax.Array, depth: ArrayLike, config: AugmentConfig) -> jax.Array:
    """(B, 4, 4) T_aug for frames of (B, H, W) ``depth``: ``sample_poses``, the translations
    scaled by ``scene_scale(depth)`` when ``config.translation_units`` is "relative"."""
    depth = jnp.asarray(depth)
    scale = scene_scale(depth) if config.translation_units == "relative" else None
    return sample_poses(key, depth.shape[0], config, depth.dtype, scale)


def view_options(config: AugmentConfig) -> dict:
    """The fields of ``ViewOptions.from_config(config)`` as keywords (its old form)."""
    return dataclasses.asdict(ViewOptions.from_config(config))


def padding_keys(key: jax.Array, batch_size: int) -> jax.Array:
    """(B,) keys of the padding noise, independent of the poses' keys drawn from the same ``key``
    (a typed key, or (B,) typed per-example keys as ``sample_poses`` takes)."""
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.ndim == 1:
        return jax.vmap(lambda k: jax.random.fold_in(k, 1))(key)
    return jax.random.split(jax.random.fold_in(key, 1), batch_size)


def augmented_views(
    image: ArrayLike,
    depth: ArrayLike,
    T_aug: ArrayLike,
    K: ArrayLike,
    config: AugmentConfig,
    noise_keys: jax.Array | None = None,
) -> AugmentedView:
    """Batched ``augment_view`` with the ``ViewOptions`` of ``config``: every field gains a
    leading (B,) axis (``telea_ms`` (B,): each example's host time).

    ``noise_keys``: (B,) keys of the padding noise, needed with ``config.padding="gauss"``.
    """
    options = ViewOptions.from_config(config)
    depth = jax.lax.stop_gradient(depth)
    if options.padding == "gauss":
        if noise_keys is None:
            raise ValueError("augment.padding='gauss' needs noise_keys")
        return jax.vmap(lambda i, d, T, k, n: augment_view(i, d, T, k, options, noise_key=n))(
            image, depth, T_aug, K, noise_keys)
    return jax.vmap(lambda i, d, T, k: augment_view(i, d, T, k, options))(image, depth, T_aug, K)


def inverse_label(T_aug: ArrayLike, mode: str = "exact") -> jax.Array:
    """(..., 4, 4) the label of the inverse chain: "exact" inv(T_aug), "negated" the official
    -T_aug (``sampling.negated_pose``)."""
    if mode == "exact":
        return invert(T_aug)
    if mode == "negated":
        return negated_pose(T_aug)
    raise ValueError(f"inverse label {mode!r} is not 'exact' or 'negated'")


def augmentation_loss(
    pose_nets: Sequence[PoseNetFn],
    w_t: ArrayLike,
    w_q: ArrayLike,
    image: ArrayLike,
    depth: ArrayLike,
    K: ArrayLike,
    key: jax.Array,
    augment_config: AugmentConfig,
    *,
    order: str = "consistent",
    translation_distance: str = "norm",
    rotation_distance: str = "quaternion",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L_aug of one batch of frames X^t.

    Samples T_aug per example (with ``translation_units="relative"`` its translation is in units
    of the median of D^t, the scene's scale), renders X^t_aug = augment_view(X^t, D^t, T_aug) and
    runs the
    PoseNet chain on (target = X^t, reference = X^t_aug) with D^t for its intermediate warps.
    Its poses are T_ref_from_tgt = T_aug_from_t: exactly T_aug (T_new_from_old), the label.
    Only the images enter the networks; T_aug only enters the loss, except with
    ``augment_config.inverse_chain`` (the official code): the chain also runs on (target =
    X^t_aug, reference = X^t), its virtual views ``inverse_warp(X^t, D^t, T_m @ T_aug)`` (D^t
    on X^t's pixels, carried into the augmented camera by T_aug, then back by T_m: the
    official inverse_warp4 with its Merge as an SE(3) product), supervised with
    ``inverse_label(T_aug, augment_config.inverse_label)``; its terms are "aug/inv/m{m}/...",
    and the loss is the sum of both chains' (official compute_aug_loss_inv).

    Args:
      pose_nets: M callables ``(target, reference) -> (B, 6)``.
      w_t, w_q: learnable scalars.
      image: (B, H, W, 3) X^t; depth: (B, H, W) its predicted depth (stop_gradient'ed here);
      K: (B, 3, 3); key: PRNG key of this batch's poses, or (B,) typed per-example keys.
      translation_distance, rotation_distance: see ``pose_distances``.

    Returns the loss (without alpha_4) and named terms: those of ``supervised_pose_loss`` plus
    "aug/hit_fraction" and "aug/fill_fraction" (mean of H' and H3) and, for the Telea filler,
    "aug/telea_ms": host wall time of the batch's inpainting (summed over the examples of this
    shard), a metric with no gradient.
    """
    image = jnp.asarray(image)
    depth = jax.lax.stop_gradient(jnp.asarray(depth, image.dtype))
    K = jnp.asarray(K, image.dtype)
    T_aug = augmentation_poses(key, depth, augment_config)
    noise_keys = padding_keys(key, image.shape[0]) if augment_config.padding == "gauss" else None
    view = augmented_views(image, depth, T_aug, K, augment_config, noise_keys)
    aug_image = jax.lax.stop_gradient(view.image)
    poses = refine_poses(pose_nets, image, aug_image, depth, K, order=order)
    distances = dict(translation_distance=translation_distance, rotation_distance=rotation_distance)
    loss, terms = supervised_pose_loss(poses, T_aug, w_t, w_q, **distances)
    if augment_config.inverse_chain:
        T_aug_fixed = jax.lax.stop_gradient(T_aug)
        poses_inverse = refine_poses(
            pose_nets, aug_image, image, depth, K, order=order, warp_pose=T_aug_fixed
        )
        label = inverse_label(T_aug_fixed, augment_config.inverse_label)
        loss_inverse, terms_inverse = supervised_pose_loss(poses_inverse, label, w_t, w_q, **distances)
        loss = loss + loss_inverse
        terms.update({k.replace("aug/", "aug/inv/", 1): v for k, v in terms_inverse.items()
                      if k.startswith("aug/m")})
        terms["aug/inv/total"] = loss_inverse
        terms["aug/total"] = loss
    terms["aug/hit_fraction"] = jnp.mean(view.hit)
    terms["aug/fill_fraction"] = jnp.mean(view.fill)
    if augment_config.filler == "telea":
        terms["aug/telea_ms"] = jax.lax.stop_gradient(jnp.sum(view.telea_ms))
    return loss, terms
