"""Random augmentation poses T_aug: per-axis clipped Gaussians (design.md 2.3, step 1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from hrjax.config import AugmentConfig
from hrjax.geometry import make_transform


def euler_to_matrix(angles: ArrayLike) -> jax.Array:
    """(..., 3) = (pitch, yaw, roll) in radians -> (..., 3, 3) rotation ``R_x(pitch) R_y(yaw) R_z(roll)``.

    Pitch turns about the camera x axis (right), yaw about y (down), roll about z (forward);
    the product order is SC-SfMLearner's ``euler2mat``, which the official code builds on.
    """
    angles = jnp.asarray(angles)
    c, s = jnp.cos(angles), jnp.sin(angles)
    one, zero = jnp.ones_like(c[..., 0]), jnp.zeros_like(c[..., 0])

    def rows(*entries):
        return jnp.stack([jnp.stack(r, axis=-1) for r in entries], axis=-2)

    cx, cy, cz = c[..., 0], c[..., 1], c[..., 2]
    sx, sy, sz = s[..., 0], s[..., 1], s[..., 2]
    R_x = rows((one, zero, zero), (zero, cx, -sx), (zero, sx, cx))
    R_y = rows((cy, zero, sy), (zero, one, zero), (-sy, zero, cy))
    R_z = rows((cz, -sz, zero), (sz, cz, zero), (zero, zero, one))
    return R_x @ R_y @ R_z


def matrix_to_euler(matrix: ArrayLike) -> jax.Array:
    """(..., 3, 3) rotation (or (..., 4, 4) transform) -> (..., 3) (pitch, yaw, roll) in radians
    with ``R = R_x(pitch) R_y(yaw) R_z(roll)``, the inverse of ``euler_to_matrix`` for |yaw| <
    90 deg (the official ``mat2euler``, its 'zyx' branch)."""
    m = jnp.asarray(matrix)[..., :3, :3]
    pitch = jnp.arctan2(-m[..., 1, 2], m[..., 2, 2])
    yaw = jnp.arctan2(m[..., 0, 2], jnp.sqrt(m[..., 1, 2] ** 2 + m[..., 2, 2] ** 2))
    roll = jnp.arctan2(-m[..., 0, 1], m[..., 0, 0])
    return jnp.stack([pitch, yaw, roll], axis=-1)


def negated_pose(T: ArrayLike) -> jax.Array:
    """(..., 4, 4) -> the pose of the negated 6-vector: translation -t, Euler angles -angles
    (``matrix_to_euler``); the official code's label ``-T_aug`` of its inverse chain, close to
    but not the inverse of T (that is ``geometry.invert``)."""
    T = jnp.asarray(T)
    return make_transform(euler_to_matrix(-matrix_to_euler(T)), -T[..., :3, 3])


def _clipped_normal(key: jax.Array, sigma, clip, dtype) -> jax.Array:
    # Clipping (not rejection) puts a point mass on +-clip, as the official code's np.clip does.
    sigma = jnp.asarray(sigma, dtype)
    clip = jnp.asarray(clip, dtype)
    return jnp.clip(sigma * jax.random.normal(key, (3,), dtype), -clip, clip)


def sample_pose_params(key: jax.Array, config: AugmentConfig, dtype=jnp.float32) -> jax.Array:
    """(6,) = (pitch, yaw, roll) in degrees and (tx, ty, tz) in depth units, as sampled.

    Translation is zero when ``config.translation`` is off (the official rotation-only setting).
    """
    key_rotation, key_translation = jax.random.split(key)
    angles_deg = _clipped_normal(key_rotation, config.rotation_sigma_deg, config.rotation_clip_deg, dtype)
    if config.translation:
        translation = _clipped_normal(
            key_translation, config.translation_sigma, config.translation_clip, dtype
        )
    else:
        translation = jnp.zeros((3,), dtype)
    return jnp.concatenate([angles_deg, translation])


def params_to_pose(params: ArrayLike) -> jax.Array:
    """(..., 6) (degrees, translation) from ``sample_pose_params`` -> (..., 4, 4) T_new_from_old."""
    params = jnp.asarray(params)
    return make_transform(euler_to_matrix(jnp.deg2rad(params[..., :3])), params[..., 3:])


def sample_pose(key: jax.Array, config: AugmentConfig, dtype=jnp.float32) -> jax.Array:
    """One random (4, 4) T_aug = T_new_from_old: ``X_new = R X_old + t`` in the camera frame.

    ``jax.vmap(sample_pose, in_axes=(0, None))(jax.random.split(key, B), config)`` gives a batch.
    """
    return params_to_pose(sample_pose_params(key, config, dtype))
