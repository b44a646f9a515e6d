"""Rigid transforms as 4x4 matrices, axis-angle and unit quaternions.

All functions broadcast over leading dimensions. A pose is named by what it maps:
``T_ref_from_tgt @ X_tgt = X_ref``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

# Below this squared angle the Rodrigues coefficients use their Taylor series.
_SMALL_ANGLE_SQ = 1e-6


def skew(v: ArrayLike) -> jax.Array:
    """(..., 3) -> (..., 3, 3) cross-product matrix, ``skew(a) @ b = a x b``."""
    v = jnp.asarray(v)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def axis_angle_to_matrix(axis_angle: ArrayLike) -> jax.Array:
    """(..., 3) rotation vector -> (..., 3, 3) rotation matrix (exact Rodrigues).

    ``R = I + a W + b W^2`` with ``W = skew(w)``, ``a = sin(t)/t`` and ``b = (1 - cos t)/t^2``,
    t = |w|. b is evaluated as ``(sin(t/2) / (t/2))^2 / 2``, which has no cancellation in
    float32. Finite value and gradient at zero: below a tiny angle both coefficients switch to
    their Taylor series, and the exact branch never sees t = 0 (its input is replaced, not
    masked, so no NaN reaches the gradient).
    """
    w = jnp.asarray(axis_angle)
    theta_sq = jnp.sum(w * w, axis=-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = jnp.where(small, 1.0, theta_sq)
    safe_theta = jnp.sqrt(safe_sq)
    half = 0.5 * safe_theta
    sinc_half = jnp.sin(half) / half
    a = jnp.where(small, 1.0 - theta_sq / 6.0 + theta_sq**2 / 120.0, jnp.sin(safe_theta) / safe_theta)
    b = jnp.where(small, 0.5 - theta_sq / 24.0 + theta_sq**2 / 720.0, 0.5 * sinc_half * sinc_half)
    W = skew(w)
    eye = jnp.eye(3, dtype=W.dtype)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def make_transform(rotation: ArrayLike, translation: ArrayLike) -> jax.Array:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) homogeneous transform."""
    R = jnp.asarray(rotation)
    t = jnp.asarray(translation, dtype=R.dtype)
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=R.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def pose_vec_to_mat(pose_vec: ArrayLike) -> jax.Array:
    """(..., 6) = (rx, ry, rz, tx, ty, tz) -> (..., 4, 4).

    The rotation is the axis-angle vector (Rodrigues), applied before the translation:
    ``X' = R X + t``. This is the parametrisation of Monodepth2's pose decoder.
    """
    v = jnp.asarray(pose_vec)
    return make_transform(axis_angle_to_matrix(v[..., :3]), v[..., 3:])


def compose(T_a_from_b: ArrayLike, T_b_from_c: ArrayLike) -> jax.Array:
    """(..., 4, 4) x (..., 4, 4) -> ``T_a_from_c = T_a_from_b @ T_b_from_c``."""
    return jnp.matmul(jnp.asarray(T_a_from_b), jnp.asarray(T_b_from_c))


def invert(T_a_from_b: ArrayLike) -> jax.Array:
    """(..., 4, 4) rigid transform -> its inverse ``T_b_from_a`` (exact, via R^T)."""
    T = jnp.asarray(T_a_from_b)
    R_t = jnp.swapaxes(T[..., :3, :3], -1, -2)
    t = T[..., :3, 3]
    return make_transform(R_t, -jnp.einsum("...ij,...j->...i", R_t, t))


def quaternion_to_matrix(quaternion: ArrayLike) -> jax.Array:
    """(..., 4) quaternion (w, x, y, z), normalised here -> (..., 3, 3) rotation matrix."""
    q = jnp.asarray(quaternion)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_quaternion(matrix: ArrayLike) -> jax.Array:
    """(..., 3, 3) rotation (or (..., 4, 4) transform) -> (..., 4) unit quaternion (w, x, y, z), w >= 0.

    Shepperd's method: of the four algebraically equal formulas, use the one whose square root
    argument is largest, so the result is accurate and differentiable for every rotation.
    """
    m = jnp.asarray(matrix)[..., :3, :3]
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    diag = jnp.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        axis=-1,
    )
    # Clamp keeps the unselected branches finite (and their gradients finite), never selected.
    s = 2.0 * jnp.sqrt(jnp.maximum(diag, 1e-12))  # 4 * |component|
    candidates = jnp.stack(
        [
            jnp.stack([s[..., 0] / 4, (m21 - m12) / s[..., 0], (m02 - m20) / s[..., 0], (m10 - m01) / s[..., 0]], -1),
            jnp.stack([(m21 - m12) / s[..., 1], s[..., 1] / 4, (m01 + m10) / s[..., 1], (m02 + m20) / s[..., 1]], -1),
            jnp.stack([(m02 - m20) / s[..., 2], (m01 + m10) / s[..., 2], s[..., 2] / 4, (m12 + m21) / s[..., 2]], -1),
            jnp.stack([(m10 - m01) / s[..., 3], (m02 + m20) / s[..., 3], (m12 + m21) / s[..., 3], s[..., 3] / 4], -1),
        ],
        axis=-2,
    )
    best = jnp.argmax(diag, axis=-1)
    onehot = jax.nn.one_hot(best, 4, dtype=m.dtype)
    q = jnp.sum(onehot[..., :, None] * candidates, axis=-2)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(matrix: ArrayLike) -> jax.Array:
    """(..., 3, 3) or (..., 4, 4) -> (..., 3) rotation vector with angle in [0, pi]."""
    q = matrix_to_quaternion(matrix)
    w, xyz = q[..., 0], q[..., 1:]
    sin_half_sq = jnp.sum(xyz * xyz, axis=-1)
    small = sin_half_sq < _SMALL_ANGLE_SQ
    sin_half = jnp.sqrt(jnp.where(small, 1.0, sin_half_sq))
    angle = 2.0 * jnp.arctan2(sin_half, w)
    # theta / sin(theta/2) -> 2 (1 + s^2 / 6) as s = sin(theta/2) -> 0 (w >= 0 keeps theta <= pi).
    factor = jnp.where(small, 2.0 * (1.0 + sin_half_sq / 6.0), angle / sin_half)
    return factor[..., None] * xyz


def mat_to_pose_vec(T: ArrayLike) -> jax.Array:
    """(..., 4, 4) -> (..., 6) = (axis-angle, translation), the inverse of ``pose_vec_to_mat``."""
    T = jnp.asarray(T)
    return jnp.concatenate([matrix_to_axis_angle(T), T[..., :3, 3]], axis=-1)
